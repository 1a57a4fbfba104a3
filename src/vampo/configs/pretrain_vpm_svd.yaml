# vampo pretrain-vpm --preset svd init=SVD_OR_VPP_DIR latents=CACHE: SVD-scale fine-tuning (GPUs; VPP: lr 1e-4).
init: svd  # fresh SVD-size UNet; pass init=DIR to fine-tune a released SVD/VPP checkpoint
clip_path: null  # the VPM folder's text_encoder/ (a converted VPP checkpoint); else clip_path=DIR (clip-vit-base-patch32)
text_dropout: 0.05
heldout: 64
loop:
  gradient_checkpointing: true
  eval_every: 5000
  steps: 100000
  batch_size: 8
  lr: 1.0e-4
  warmup_steps: 500
  log_every: 50
  checkpoint_every: 2000
  device: cuda
  mixed_precision: bf16
