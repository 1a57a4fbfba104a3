"""Stateless EDM diffusion math: schedules, preconditioning, samplers with log-probs. No I/O."""

from vampo.diffusion.edm import (
    EDM_DEFAULT,
    SVD_VPRED,
    EDMDenoiser,
    Preconditioning,
    denoising_loss,
    loss_weight,
    sample_training_sigmas,
    scalings,
)
from vampo.diffusion.samplers import (
    AncestralStep,
    HybridSample,
    StepInfo,
    ancestral_step,
    append_dims,
    euler_sample,
    euler_step,
    gaussian_log_prob,
    get_ancestral_step,
    hybrid_sample,
    step_log_prob,
    to_d,
)
from vampo.diffusion.schedules import check_sigmas, karras_sigmas

__all__ = [
    "EDM_DEFAULT",
    "SVD_VPRED",
    "AncestralStep",
    "EDMDenoiser",
    "HybridSample",
    "Preconditioning",
    "StepInfo",
    "ancestral_step",
    "append_dims",
    "check_sigmas",
    "denoising_loss",
    "euler_sample",
    "euler_step",
    "gaussian_log_prob",
    "get_ancestral_step",
    "hybrid_sample",
    "karras_sigmas",
    "loss_weight",
    "sample_training_sigmas",
    "scalings",
    "step_log_prob",
    "to_d",
]
