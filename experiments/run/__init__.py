"""One run: its config, run in process (`zenform sim`) or launched as processes; its directory."""
