"""The crowd simulator: pure numpy (no torch), batched over episodes."""
