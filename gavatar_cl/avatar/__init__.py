"""The GaussianAvatar model: UV-space Gaussians decoded from a feature tensor."""

from gavatar_cl.avatar.model import AvatarConfig, AvatarModel, Rendered

__all__ = ["AvatarConfig", "AvatarModel", "Rendered"]
