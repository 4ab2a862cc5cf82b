"""Built-in robot data: ctpdc's own URDFs and the registry (registry.toml)."""
