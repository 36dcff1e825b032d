"""``python -m nfcodec`` runs the command line."""

from .cli import main

main()
