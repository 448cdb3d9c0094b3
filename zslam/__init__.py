"""The ``zslam`` command line and its offline tools (replay, smooth, diff, info, eval, import,
plot, view): one module per command; the pipeline's processes live in ``nodes``."""
