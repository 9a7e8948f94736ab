"""realissim camera client."""
