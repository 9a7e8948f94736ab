"""realissim lab client."""
