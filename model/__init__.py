"""The MFTraj network and its slim trainer; reads only the shards written by ``mftraj.pipeline``."""
