"""The fault catalog (catalog.toml) and its runner: `hicdev faults` (docs/safety.md)."""
