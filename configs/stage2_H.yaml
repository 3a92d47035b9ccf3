# Stage 2 of the paper (appendix A.3, Table 6): PointDiT-H fine-tuned at 512x512 on the 11-dataset mixture,
# initialised from stage 1 (fixed positional embedding interpolated bicubically 16x16 -> 32x32).
# blr 1e-4, constant (no warm-up), 3 epochs, 128 H100s in the paper; global batch 1024 (our choice, as stage 1).
# Batch: global_batch 1024 = 128 GPUs x 8 per GPU here. If your per-GPU batch is fixed (memory), set
# data.global_batch = per-GPU batch x number of GPUs (it must divide evenly; no gradient accumulation, as in
# the paper) and leave blr as it is: lr = blr x global_batch / 256 follows (linear scaling), warm-up and epochs
# are in epochs so they cover the same samples in fewer or more steps; the EMA decays are per step (a bigger
# batch makes their horizon longer in samples).
# E.g. B's and L's 16 per GPU on the paper's 128 GPUs for H: data.global_batch=2048 (2x), lr 8.0e-04
# (Table 6 gives 2x the GPUs for H; whether the paper also used 2x the batch is not stated).
model: {name: H, resolution: 512, encoder_weights: weights/dinov3-vith16plus}
data: {source: mixtures/stage2.parquet, global_batch: 1024, num_workers: 10, augment: stage2}
optim: {blr: 1.0e-4, warmup_epochs: 0, epochs: 3}
log: {every: 50, image_every: 1000}
run: {out: runs/stage2_H, init_from: runs/stage1_H/checkpoints/last.pt, checkpoint_every: 1000, device: cuda, precision: bf16, compile: true}
