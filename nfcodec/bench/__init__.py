"""Benchmarks a user can run (``nfcodec bench ...``): each prints a table of
figures measured on this machine, side by side in one run, and can write them
to a file. They sit above the encoder, decoder and media layers, like the CLI."""
