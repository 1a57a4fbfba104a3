"""Evaluation: the CALVIN chain protocol, visual-dynamics metrics, vision–action coupling."""
