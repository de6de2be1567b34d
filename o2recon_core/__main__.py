"""`python -m o2recon_core` is the same as the `o2recon` command."""

from o2recon_core.cli import main

raise SystemExit(main())
