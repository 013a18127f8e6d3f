"""The VLA model: pure nn.Modules (no Lightning). encoders -> backbone (LLM) -> rule tokens -> action decoder."""
