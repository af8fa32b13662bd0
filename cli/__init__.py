"""The `uvilar` command line: argument parsing only; all work is in the library."""
