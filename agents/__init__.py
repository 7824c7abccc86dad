"""Learning: networks, buffers, D3QN and baselines, training loop (not yet built)."""
