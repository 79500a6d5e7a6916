"""glossplan simulation core: pure functions on immutable values (SI units inside)."""
