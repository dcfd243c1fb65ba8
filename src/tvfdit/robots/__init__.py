"""Hardware robots: the CobotMagic (AgileX Piper) driver and its cameras."""
