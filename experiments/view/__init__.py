"""`zenform view`: watch a run in the browser, live over Zenoh or replayed from its log."""
