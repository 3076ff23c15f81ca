"""voltzone.bus."""
