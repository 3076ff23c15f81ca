"""voltzone.orchestrator."""
