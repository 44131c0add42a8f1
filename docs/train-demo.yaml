# The CPU recipe of docs/training.md (make train-demo): a small UD-VLA on CALVIN articulated subtasks.
cameras: [rgb_static, rgb_gripper]
grids: [8, 4]            # 64x64 static view -> 8x8 codes, gripper view at 32x32 -> 4x4 codes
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
steps: 2500
batch_size: 16
lr: 0.001
warmup: 100
grad_clip: 5.0
omega: 0.5
checkpoint_every: 500
holdout_episodes: 4
threads: 1
