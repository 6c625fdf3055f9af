"""A checkpoint on a training run's own validation sets (the numbers `val.jsonl` holds for the run's steps):

    .venv/bin/python notes/weights/val.py RUN CKPT      # e.g. /work/runs/stage20 mafnet_ros/weights/mafnet.pt

Gives the shipped weights' score on a stage's val set (its seed differs per stage), so that a stage's
`val.jsonl` lines read against the file it started from. ~30 s on 2 cores.
"""
import sys

import torch
import yaml

from mafnet_ros.inference import StereoEstimator
from mafnet_ros.train import build_validation_data, config_from_saved, validate

torch.set_num_threads(2)
cfg = config_from_saved(yaml.safe_load(open(f"{sys.argv[1]}/config.yaml")))
print(validate(StereoEstimator.load(sys.argv[2]).model, build_validation_data(cfg), cfg.max_disparity))
