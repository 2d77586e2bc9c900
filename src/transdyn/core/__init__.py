"""Core utilities every layer uses: the config, the grid's names, atomic files, logging."""
