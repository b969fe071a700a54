"""Command-line programs: the demo, the MRCLAM replay (offline and through the node)."""
