"""The jobs people run (simulate, record, import, run, view, diff, eval, bundle, ...) and the log I/O."""
