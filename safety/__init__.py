"""Certificates and the runtime shield: GP band, grid certification, artifact, shield."""
