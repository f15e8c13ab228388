"""train: the ``unicycle`` command-line tools (design, demo, ...)."""
