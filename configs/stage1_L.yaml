# Stage 1 of the paper (appendix A.3, Table 6): PointDiT-L at 256x256 on SceneNet-RGBD.
# AdamW (0.9, 0.95), wd 0, lr = blr x global batch / 256 with blr 5e-5, 5 warm-up epochs, then constant, 30 epochs.
# The paper trains on 16 H100s; it does not give the global batch: we use JiT's 1024 (= 16 GPUs x 64).
# Launch: torchrun --nproc_per_node 8 --nnodes 2 ... -m pointdit.cli train --config configs/stage1_L.yaml
# Batch: global_batch 1024 = 16 GPUs x 64 per GPU here. If your per-GPU batch is fixed (memory), set
# data.global_batch = per-GPU batch x number of GPUs (it must divide evenly; no gradient accumulation, as in
# the paper) and leave blr as it is: lr = blr x global_batch / 256 follows (linear scaling), warm-up and epochs
# are in epochs so they cover the same samples in fewer or more steps; the EMA decays are per step (a bigger
# batch makes their horizon longer in samples).
# E.g. 64 per GPU on 8 GPUs: data.global_batch=512, lr 1.0e-04.
model: {name: L, resolution: 256, encoder_weights: weights/dinov3-vitl16}
data: {source: mixtures/stage1.parquet, global_batch: 1024, num_workers: 10, augment: stage1}
optim: {blr: 5.0e-5, warmup_epochs: 5, epochs: 30}
log: {every: 50, image_every: 2000}
run: {out: runs/stage1_L, checkpoint_every: 2000, device: cuda, precision: bf16, compile: true}
