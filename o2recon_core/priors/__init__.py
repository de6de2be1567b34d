"""Priors for what nobody saw: mirror symmetry and support on the floor, as soft terms on the field."""
