"""Rigid motions: SO(3), SE(2), SE(3), single and batched, and the argument checks they share."""
