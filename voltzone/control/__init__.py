"""voltzone.control."""
