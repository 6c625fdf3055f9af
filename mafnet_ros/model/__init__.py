"""MAFNet in PyTorch (paper: shared/paper/MAFNet.tex)."""
from .config import VARIANTS, MAFNetConfig, Preprocess
from .loss import UNMATCHED_BORDER, loss_pixel_counts, mafnet_loss
from .mafnet import MAFNet

__all__ = ["MAFNet", "MAFNetConfig", "Preprocess", "VARIANTS", "UNMATCHED_BORDER", "loss_pixel_counts", "mafnet_loss"]
