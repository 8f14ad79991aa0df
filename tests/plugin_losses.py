"""Plug-in losses (``loss=plugin_losses:<Class>``) that break a contract, for the bad-input tests."""

from __future__ import annotations

from torchrl.objectives import TD3Loss


class SilentTD3(TD3Loss):
    """TorchRL's TD3 that writes no ``td_error`` into its batch: prioritized replay refuses it."""

    def forward(self, tensordict):
        out = super().forward(tensordict)
        tensordict.del_(self.tensor_keys.priority)
        return out
