"""The ``nfcodec`` command (``python -m nfcodec`` too): the command line, started so it shares the CPU.

OpenMP reads its wait policy once, when PyTorch loads it, so it is set here,
before anything imports torch: threads that wait at the end of a parallel
region sleep instead of spinning, and give their core to whatever else runs
(another encode, a browser, a busy thread) rather than hold it while the
thread they wait for has none (docs/notes.md#sharing-the-cpu). A policy the
user exported is kept.
"""

import os


def main() -> None:
    """Run the command line with OpenMP's passive wait policy unless one was chosen."""
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    from .cli import main as command_line

    command_line()


if __name__ == "__main__":  # not when multiprocessing imports this module in a worker
    main()
