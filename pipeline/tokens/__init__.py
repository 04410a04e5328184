"""IL's training samples: token shards written and loaded (shards), streamed through a shuffle buffer (stream)."""
