"""The compound loss of SPEC §7, per sample, plus the unweighted metrics sweeps rank by.

For network outputs ``out (m, 7, 7)`` (rows: the 7 Siamese descriptor rows; columns: V-hat and
its six derivatives) and labels ``V (m)``, ``dV (m, 6)``::

    l_d = alpha/m sum_k (V_hat_k - V_k)^2 + beta/(6m) sum_k sum_i (dV_hat_ik - dV_ik)^2
    l_c = 1/(6m) sum_k sum_i (dV_hat_ik - (V_hat(theta_k + dtheta e_i) - V_hat(theta_k)) / dtheta)^2
    L   = l_d + gamma l_c

Every term is returned per sample (``(m,)``), so a validation epoch can be traced sample by
sample; the batch loss is the mean of the per-sample ``loss``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def clf_loss(out: torch.Tensor, V: torch.Tensor, dV: torch.Tensor, *, alpha, beta, gamma, dtheta) -> dict:
    """Per-sample loss terms and metrics, each ``(m,)``."""
    V_hat, dV_hat = out[:, 0, 0], out[:, 0, 1:]
    V_perturbed = out[:, 1:, 0]  # V-hat at theta + dtheta e_i; its derivative outputs are unused
    siamese = (V_perturbed - V_hat[:, None]) / dtheta
    l_V = (V_hat - V) ** 2
    l_grad = ((dV_hat - dV) ** 2).mean(-1)
    l_d = alpha * l_V + beta * l_grad
    l_c = ((dV_hat - siamese) ** 2).mean(-1)
    cosine = F.cosine_similarity(dV_hat, dV, dim=-1, eps=1e-12)
    return {
        "loss": l_d + gamma * l_c,
        "l_d": l_d,
        "l_d_V": alpha * l_V,  # the V part of l_d
        "l_d_grad": beta * l_grad,  # the gradient part of l_d
        "l_c": l_c,
        "mse_V": l_V,  # unweighted: mean squared error of V
        "mse_dV": l_grad,  # unweighted: mean squared error of the six derivatives
        "cosine": cosine,
        # u = -mu dV_hat decreases the true V iff dV . dV_hat > 0 (mu > 0).
        "descent": ((dV_hat * dV).sum(-1) > 0).float(),
        "V_pred": V_hat,
        "grad_error": (dV_hat - dV).norm(dim=-1),
    }
