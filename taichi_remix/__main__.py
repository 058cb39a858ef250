"""``python -m taichi_remix``: the ``taichi-remix`` command, for environments without the console script."""

from taichi_remix.cli.main import main

main()
