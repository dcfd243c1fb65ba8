"""Real robots: the CobotMagic (AgileX Piper) driver, cameras, the leader-follower recorder."""
