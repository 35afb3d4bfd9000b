"""Closed-loop control: shape servoing, manipulation-point selection, retraction goals."""
