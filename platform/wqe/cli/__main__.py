"""``python -m wqe.cli``: the ``platform`` command."""

from wqe.cli import main

main()
