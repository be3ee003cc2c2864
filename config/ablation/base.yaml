# The reduced CPU config of the ablation (README "Accuracy check"). Every variant trains with it;
# the variant comes from --variant. Model and optimiser are config/demo.yaml's, so the neuroloc
# row is the bundled demo model's recipe on the same scene (the demo scene without --bag):
#   neuroloc synth out/ablation2/scene --seed 5 --frames 150 --size 160x120 --train-sequences 4
#   OMP_NUM_THREADS=1 nice neuroloc train 7scenes out/ablation2/scene \
#       --config config/ablation/base.yaml --variant V --out out/ablation2/V
#   neuroloc export out/ablation2/V/last.pt -o out/ablation2/V/model.pt
#   neuroloc eval out/ablation2/V/model.pt 7scenes out/ablation2/scene --baselines \
#       --out out/ablation2/V/eval
# for V in posenet, base, hebbian, neuroloc.
# Changes from the paper's defaults, all for a CPU budget of minutes per variant:
#   backbone resnet18 instead of resnet34, D = 256 instead of 2048, 96 px crops instead of 256,
#   10 epochs instead of 1200 (a smaller, faster network that the 600 training images can fit);
#   no ImageNet weights (none are available offline), so the backbone trains from scratch, hence
#   lr 1e-3 instead of 3e-5, batch 32 instead of 128 (more steps per epoch), dropout 0.2 instead
#   of 0.5 and weight decay 0 instead of 5e-3 (with the paper's decay and dropout a first attempt
#   underfitted: training position L1 stalled at 0.53 normalised units after 25 epochs).
#   validate_every 1 instead of 5 (demo: 4) only logs the test median every epoch, to judge the
#   noise; validation draws no training randomness (the RNGs are seeded per epoch).
model:
  backbone: resnet18
  feat_dim: 256
  input_size: 96
  dropout: 0.2
epochs: 10
batch_size: 32
lr: 1.0e-3
weight_decay: 0.0
seed: 0
validation: test
validate_every: 1
checkpoint_every: 4
device: cpu
