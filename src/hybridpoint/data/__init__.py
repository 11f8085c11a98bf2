"""Data side of the pipeline: I/O, the grid pyramid, the hybrid point sampler, datasets."""
