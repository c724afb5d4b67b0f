"""Losses and lifelong-learning regularizers (one module per loss)."""

from .base import Regularizer, StepBatch, trainable_parameters
from .ewc import EWC
from .ifgir import IFGIR
from .kd import KD
from .mas import MAS
from .quadratic import QuadraticPenalty
from .rkd import RKD
from .rmas import RMAS
from .si import SI
from .similarity import cosine_matrix, grams, triplet_grams
from .triplet import DEFAULT_MARGIN, triplet_loss

__all__ = [
    "Regularizer", "StepBatch", "trainable_parameters", "QuadraticPenalty",
    "RMAS", "MAS", "EWC", "SI", "KD", "RKD", "IFGIR",
    "triplet_loss", "DEFAULT_MARGIN", "cosine_matrix", "triplet_grams", "grams",
]
