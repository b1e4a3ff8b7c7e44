"""Env configs (cheap, registered on import) and env implementations (MuJoCo, imported lazily)."""
