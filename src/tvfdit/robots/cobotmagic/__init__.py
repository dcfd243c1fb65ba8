"""The CobotMagic: four AgileX Piper arms over CAN through the official SDK (``tvfdit[cobotmagic]``)."""
