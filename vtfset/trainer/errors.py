class TrainerError(ValueError):
    """A user-facing trainer error (missing or corrupt checkpoint, no shards, bad config): one line,
    naming the file or key at fault. The command line maps it to exit code 2."""
