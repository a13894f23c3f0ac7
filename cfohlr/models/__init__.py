"""Neural parts of CFOHLR: task encoder, decoders and prior, contrastive losses, coarse experts,
hypernetwork fine head, and the Agent that assembles them per variant."""

from cfohlr.models.agent import Agent
from cfohlr.models.contrastive import holistic_contrastive_loss, local_contrastive_loss

__all__ = ["Agent", "holistic_contrastive_loss", "local_contrastive_loss"]
