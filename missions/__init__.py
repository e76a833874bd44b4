"""Bundled mission files: the paper's training scene and its three test scenes (see docs/missions.md)."""
