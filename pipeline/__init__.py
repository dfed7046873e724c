"""Offline preprocessing: raw datasets -> canonical tracks -> behavior features -> samples."""
