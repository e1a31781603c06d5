"""Running the algorithm: the grid of a run, its spec, the loop (chunks, checkpoints, resume), run folders,
the layout over devices and processes, checkpoints, the folder lock, the compilation cache, loggers, the
progress display, stopping on a signal, and sweeps."""
