# The paper's settings (NeuroLoc, "Implementation Details"), for reproducing its tables:
#   neuroloc train 7scenes /data/7scenes/chess --config config/paper.yaml --pretrained-backbone resnet34.pth
# It keeps the paper's log-quaternion target, constant learning rate, per-axis position scale and
# random crops; model selection on the test split is AtLoc's and MapNet's practice for their tables
# (it flatters every number measured on that split: say so beside them). The Hebbian storage is
# our well-conditioned form of the paper's rule (docs/deviations/hebbian.md); there is no switch
# back to the unbounded one.
model:
  variant: neuroloc
  backbone: resnet34
  feat_dim: 2048
  input_size: 256
  dropout: 0.5
  heads: 2
  direction_bins: 8
  rotation: logq
epochs: 1200
batch_size: 128
lr: 3.0e-5
weight_decay: 5.0e-3
loss_alpha: 0.0
loss_beta: -3.0
loss_gamma: 0.0
grid_cells: 40
schedule: constant
warmup_epochs: 0
precision: fp32
position_scale: axis
train_crop: random
validation: test
