"""Offline design of controllers: plant models, IT2 fuzzy logic, T-S models, LMIs, LQR."""
