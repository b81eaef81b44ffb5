"""EvoGym tasks as functional environments, and the replay parity contract."""
