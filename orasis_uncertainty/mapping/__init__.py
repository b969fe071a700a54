"""The relative-transform store: pose-graph components, the store facade, SQLite persistence."""
