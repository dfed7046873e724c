"""Seeded highway microsimulation written in the exact raw layout of each dataset (``mftraj synth``)."""
