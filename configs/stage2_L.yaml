# Stage 2 of the paper (appendix A.3, Table 6): PointDiT-L fine-tuned at 512x512 on the 11-dataset mixture,
# initialised from stage 1 (fixed positional embedding interpolated bicubically 16x16 -> 32x32).
# blr 1e-4, constant (no warm-up), 5 epochs, 64 H100s in the paper; global batch 1024 (our choice, as stage 1).
# Batch: global_batch 1024 = 64 GPUs x 16 per GPU here. If your per-GPU batch is fixed (memory), set
# data.global_batch = per-GPU batch x number of GPUs (it must divide evenly; no gradient accumulation, as in
# the paper) and leave blr as it is: lr = blr x global_batch / 256 follows (linear scaling), warm-up and epochs
# are in epochs so they cover the same samples in fewer or more steps; the EMA decays are per step (a bigger
# batch makes their horizon longer in samples).
# E.g. 16 per GPU on 16 GPUs: data.global_batch=256, lr 1.0e-04.
model: {name: L, resolution: 512, encoder_weights: weights/dinov3-vitl16}
data: {source: mixtures/stage2.parquet, global_batch: 1024, num_workers: 10, augment: stage2}
optim: {blr: 1.0e-4, warmup_epochs: 0, epochs: 5}
log: {every: 50, image_every: 1000}
run: {out: runs/stage2_L, init_from: runs/stage1_L/checkpoints/last.pt, checkpoint_every: 1000, device: cuda, precision: bf16, compile: true}
