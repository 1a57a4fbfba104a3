"""vampo: GRPO post-training of the video prediction model of a video action model (VAMPO)."""

__version__ = "0.1.0"
