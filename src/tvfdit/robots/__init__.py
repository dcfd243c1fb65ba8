"""Hardware robots: the CobotMagic (AgileX Piper) driver, its cameras, and the leader-follower recorder."""
