"""Files, config schemas, caches and progress bars."""
