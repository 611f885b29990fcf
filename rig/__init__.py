"""rig: drive the DISCO-style acquisition rig and record capture sessions (no torch needed)."""
