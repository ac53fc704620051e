"""Driving evaluation (issue 25): a plan scored by driving it, NAVSIM-style on logged frames and, later,
closed-loop in the synthetic world. Above eval in the import layers: it uses the simulator and the
metrics floor's scorer (`occvla.metrics.pdm_score`)."""
