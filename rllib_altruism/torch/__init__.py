"""Torch parts of the altruism learners (the loss and the meta-step maths)."""
