"""voltzone.zones."""
