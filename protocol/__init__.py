"""The wire contract shared by twind and every client: keys, messages, codec, validation."""
