"""Data: LeRobotDataset v3 read/write, ALOHA HDF5 import, training samples, statistics."""
