"""Model definitions of the offline dynamics study (paper Table 3), except the SDM itself.

The SDM is the CADE network's SDM head (:mod:`cade.export.cade.network`); this module holds
the models it is compared against:

* :class:`SDMMLP` -- an MLP that predicts the 256 next-observation cells directly,
* :class:`VAE` -- the 4x128x128 (RGB + mask) variational auto-encoder with a 64-d latent
  that the latent dynamics models work in (pre-trained, then frozen),
* :class:`LatentGRU` -- LDM: a GRU (hidden 128) that predicts the next latent,
* :class:`LatentMLP` -- LDM-MLP: a [128, 64] ReLU MLP that predicts the next latent.

Sizes follow the paper's "Semantic Dynamics Model Evaluation" section.
"""

from __future__ import annotations

import torch
from torch import nn

from cade.contract import MASK_SIZE, OBS_DIM, ONE_HOT_DIM

LATENT_DIM = 64
"""Size of the VAE latent the latent dynamics models predict (paper: 64)."""
VAE_HIDDEN = (16, 32, 64, 128)
"""Channels of the VAE's stride-2 convolution stages (paper: [16, 32, 64, 128])."""
VAE_CHANNELS = 4
"""RGB + water mask."""


def count_parameters(module: nn.Module) -> int:
    """Number of parameters of ``module`` (frozen ones included)."""
    return sum(p.numel() for p in module.parameters())


class SDMMLP(nn.Module):
    """SDM-MLP: (obs, action one-hot) -> [64, 64] tanh -> 256 cells, sigmoid.

    The same trunk as the SDM; the head predicts the next observation cell by cell
    instead of 8 homography corner offsets, so it has no geometric prior.
    """

    def __init__(self, hidden: tuple[int, ...] = (64, 64)) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        width = OBS_DIM + ONE_HOT_DIM
        for h in hidden:
            layers += [nn.Linear(width, h), nn.Tanh()]
            width = h
        layers.append(nn.Linear(width, OBS_DIM))
        self.net = nn.Sequential(*layers)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``obs[B,256]``, ``action[B,12]`` -> next observation ``[B,256]`` in (0, 1)."""
        return torch.sigmoid(self.net(torch.cat([obs, action], dim=-1)))


class VAE(nn.Module):
    """Convolutional VAE of a 4x128x128 image (RGB + water mask, values in [0, 1]).

    Encoder: four stride-2 3x3 convolutions with the channels of :data:`VAE_HIDDEN`
    (128 -> 8 pixels), BatchNorm and LeakyReLU, then linear maps to the latent mean and
    log-variance. Decoder: the mirror image with transposed convolutions and a sigmoid.
    The latent dynamics models use the mean embedding (no sampling), as in the paper.
    """

    def __init__(self, latent_dim: int = LATENT_DIM, hidden: tuple[int, ...] = VAE_HIDDEN) -> None:
        super().__init__()
        self.latent_dim = latent_dim
        enc: list[nn.Module] = []
        c = VAE_CHANNELS
        for h in hidden:
            enc += [nn.Conv2d(c, h, 3, stride=2, padding=1), nn.BatchNorm2d(h), nn.LeakyReLU()]
            c = h
        self.encoder = nn.Sequential(*enc)
        self.bottom = MASK_SIZE // 2 ** len(hidden)
        flat = hidden[-1] * self.bottom * self.bottom
        self.fc_mu = nn.Linear(flat, latent_dim)
        self.fc_logvar = nn.Linear(flat, latent_dim)
        self.fc_dec = nn.Linear(latent_dim, flat)
        dec: list[nn.Module] = []
        rev = list(reversed(hidden))
        for a, b in zip(rev[:-1], rev[1:], strict=True):
            dec += [
                nn.ConvTranspose2d(a, b, 3, stride=2, padding=1, output_padding=1),
                nn.BatchNorm2d(b),
                nn.LeakyReLU(),
            ]
        dec += [
            nn.ConvTranspose2d(rev[-1], VAE_CHANNELS, 3, stride=2, padding=1, output_padding=1),
            nn.Sigmoid(),
        ]
        self.decoder = nn.Sequential(*dec)
        self.hidden = hidden

    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``x[B,4,128,128]`` -> latent mean and log-variance, each ``[B,latent_dim]``."""
        f = self.encoder(x).flatten(1)
        return self.fc_mu(f), self.fc_logvar(f)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """``z[B,latent_dim]`` -> reconstruction ``[B,4,128,128]`` in (0, 1)."""
        f = self.fc_dec(z).view(-1, self.hidden[-1], self.bottom, self.bottom)
        return self.decoder(f)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Reparameterised reconstruction, mean and log-variance (for training)."""
        mu, logvar = self.encode(x)
        z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar)
        return self.decode(z), mu, logvar


class LatentGRU(nn.Module):
    """LDM: a 1-layer GRU (hidden 128) over (latent, action one-hot) -> next latent.

    The next latent is ``z + Linear(h)``: the GRU predicts the change of the latent, which
    starts training at the identity prediction instead of at zero.
    """

    def __init__(self, latent_dim: int = LATENT_DIM, hidden: int = 128) -> None:
        super().__init__()
        self.hidden_size = hidden
        self.gru = nn.GRU(latent_dim + ONE_HOT_DIM, hidden, num_layers=1, batch_first=True)
        self.out = nn.Linear(hidden, latent_dim)

    def forward(
        self, z: torch.Tensor, action: torch.Tensor, h: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``z[B,T,64]``, ``action[B,T,12]``, ``h[1,B,128]`` (zeros when None) ->
        next latents ``[B,T,64]`` and the final hidden state."""
        y, h_next = self.gru(torch.cat([z, action], dim=-1), h)
        return z + self.out(y), h_next


class LatentMLP(nn.Module):
    """LDM-MLP: (latent, action one-hot) -> [128, 64] ReLU -> next latent (``z + delta``)."""

    def __init__(self, latent_dim: int = LATENT_DIM, hidden: tuple[int, ...] = (128, 64)) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        width = latent_dim + ONE_HOT_DIM
        for h in hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        layers.append(nn.Linear(width, latent_dim))
        self.net = nn.Sequential(*layers)

    def forward(self, z: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``z[...,64]``, ``action[...,12]`` -> next latent ``[...,64]``."""
        return z + self.net(torch.cat([z, action], dim=-1))
