"""Joint DSP: per-joint law, gains and their validation (Albu-Schaeffer & Hirzinger 2001)."""
