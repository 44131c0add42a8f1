# The LIBERO-Goal CPU recipe of docs/training.md (make train-demo-libero): a small UD-VLA on the 10 LIBERO-Goal
# tasks, recorded from init states 10..17 of each task, evaluated on the official trials 0..9.
cameras: [agentview, wrist]
grids: [8, 4]            # 64x64 agent view -> 8x8 codes, wrist view at 32x32 -> 4x4 codes
chunk: 10
future_offset: 10
fast_scale: 10.0
fast_vocab: 256
vq_codebook: 256
vq_steps: 600
hidden_size: 128
layers: 4
heads: 4
kv_heads: 2
intermediate_size: 384
steps: 3000
batch_size: 16
lr: 0.001
warmup: 100
grad_clip: 5.0
omega: 0.5
checkpoint_every: 500
holdout_episodes: 0
threads: 2
