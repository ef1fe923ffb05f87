"""Fixtures built in code, shared by the tests and the benchmarks: a torch-free toy bundle, synthetic path
images and datasets, tiny trained models, and an edge-serve launcher. Never imported by the product itself."""
