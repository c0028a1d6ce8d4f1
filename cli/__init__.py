"""The `hybrid-impulse` command line."""
