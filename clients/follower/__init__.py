"""realissim follower client."""
