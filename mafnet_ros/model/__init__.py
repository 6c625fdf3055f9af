"""MAFNet in PyTorch (paper: shared/paper/MAFNet.tex)."""
from .config import VARIANTS, MAFNetConfig, Preprocess
from .loss import loss_pixel_counts, mafnet_loss
from .mafnet import MAFNet

__all__ = ["MAFNet", "MAFNetConfig", "Preprocess", "VARIANTS", "loss_pixel_counts", "mafnet_loss"]
