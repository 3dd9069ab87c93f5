"""The `geosem` command: parses options, builds configs, calls `sim` and `model`, prints results."""
