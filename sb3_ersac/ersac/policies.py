"""ERSAC's policy: SAC's, whose features extractor encodes the past-state block, with one past-state encoder
shared by the actor and the critic."""

from __future__ import annotations

from typing import Any

from stable_baselines3.common.type_aliases import Schedule
from stable_baselines3.sac.policies import SACPolicy

from sb3_ersac.common.past_block import PastStateEncoder, PastStateExtractor
from sb3_ersac.common.policies import ExpandedStatePolicy

__all__ = ["ERSACPolicy", "MlpPolicy", "PastStateEncoder", "PastStateExtractor"]


class ERSACPolicy(ExpandedStatePolicy, SACPolicy):
    """SAC's actor-critic policy, built by ERSAC on the expanded observation space.

    ERSAC passes :class:`PastStateExtractor` as ``features_extractor_class``, so the actor, the critic and the
    target critic each own an extractor ``[g(s) ; f(s^p)]`` (SAC's ``share_features_extractor=False``). With
    ``share_past_encoder`` (the default), the actor's extractor holds the critic's past-state encoder ``f``
    instead of its own: ERSAC's ``train`` computes ``f`` once per batch, the critic's loss trains it, and the
    actor reads it detached (the actor's optimizer leaves it out). The target critic keeps its own copy, which
    SAC's Polyak update moves with the rest of the critic. ``g``, the env observation's extractor, stays one per
    network as in SAC.

    Every argument is SAC's (:class:`~stable_baselines3.sac.policies.SACPolicy`), plus:

    :param share_past_encoder: one past-state encoder for the actor and the critic, computed once per batch
        (True), or one per network, each trained by its network's loss and computed at every network call
        (False: slower, see ``docs/ersac.md``). Needs ``share_features_extractor=False``.
    """

    def __init__(self, *args: Any, share_past_encoder: bool = True, **kwargs: Any) -> None:
        self.share_past_encoder = share_past_encoder
        super().__init__(*args, **kwargs)

    def _build(self, lr_schedule: Schedule) -> None:
        super()._build(lr_schedule)
        # without the past-state block (use_past_state=False) there is no encoder to share: SAC's policy as it is
        if not (self.share_past_encoder and isinstance(self.actor.features_extractor, PastStateExtractor)):
            return
        if self.share_features_extractor:
            raise ValueError(
                "ERSACPolicy got share_features_extractor=True with share_past_encoder=True: SB3's sharing already "
                "gives the actor and the critic one whole extractor, trained by the actor's loss. Pass "
                "share_past_encoder=False with it."
            )
        critic_extractor = self.critic.features_extractor
        assert isinstance(critic_extractor, PastStateExtractor)
        self.actor.features_extractor.past_encoder = critic_extractor.past_encoder
        # the actor reads the critic's encoder; its own optimizer leaves the encoder out
        actor_parameters = [
            parameter
            for name, parameter in self.actor.named_parameters()
            if not name.startswith("features_extractor.past_encoder.")
        ]
        self.actor.optimizer = self.optimizer_class(
            actor_parameters,
            lr=lr_schedule(1),  # type: ignore[call-arg]
            **self.optimizer_kwargs,
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {**super()._get_constructor_parameters(), "share_past_encoder": self.share_past_encoder}


MlpPolicy = ERSACPolicy
