"""Running many objects: the executors (a local process pool or Ray) and `o2recon run-scene`."""
