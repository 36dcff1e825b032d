"""``python -m nfcodec`` runs the command line."""

from .cli import main

if __name__ == "__main__":  # not when multiprocessing imports this module in a worker
    main()
