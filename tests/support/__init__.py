"""Test oracles and builders shared by tests and benchmarks, kept out of the occvla package (the model
never runs them): the joint attention mask as a pure function, the dense single-sequence reference of
the joint model, and random DrivingBatches. Tests import them as `from ..support.X import ...`
(--import-mode=importlib resolves it); benchmarks put tests/ on sys.path and import `support.X`."""
