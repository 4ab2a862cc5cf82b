"""Built-in scenario configs (TOML), one per built-in robot scenario."""
