"""Files, config schemas, caches, progress bars and plot styles."""
