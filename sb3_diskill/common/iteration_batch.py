"""One iteration's samples, carried between the phases of an algorithm's ``_iteration``.

Every black-box algorithm iterates the same way: sample contexts and one parameter vector for each (no simulation),
execute them all in one batch, then update from the returns. :class:`IterationBatch` holds what the sampling phase
drew and, after :meth:`IterationBatch.with_returns`, what the execution gave; the updates read it and change nothing
in it. Algorithms that need more of the sampling phase (Di-SkilL's env batch and old log-probabilities, SVSL's
components) subclass it.

On a replanning task (:mod:`sb3_diskill.moe.replanning`) an episode runs m plans: :class:`PlanBatch` holds every
plan's observation and parameters, the segment returns and which plans were executed, and
:meth:`PlanBatch.samples` lays the plans out as the samples of the expert and critic updates.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TypeVar

import torch as th

from sb3_diskill.moe.replanning import augmented_returns_to_go, plan_weights

SelfIterationBatch = TypeVar("SelfIterationBatch", bound="IterationBatch")


@dataclass(frozen=True, kw_only=True, eq=False)
class PlanBatch:
    """The plans of an iteration's episodes on a replanning task: K groups of n episodes of m plans each.

    :param observations: (K, n, m, d_obs) the plan observations z_j (a plan that was not executed: its row's last)
    :param params: (K, n, m, dtheta) the parameters drawn for every plan (those of plans not executed are ignored)
    :param segment_returns: (K, n, m) r_j (None until executed); they sum to the episodes' returns
    :param mask: (K, n, m) bool, the plans that were executed (a rejected plan counts: it is a sample), None until
        executed
    """

    observations: th.Tensor  # (K, n, m, d_obs)
    params: th.Tensor  # (K, n, m, dtheta)
    segment_returns: th.Tensor | None = None  # (K, n, m)
    mask: th.Tensor | None = None  # (K, n, m) bool

    @property
    def num_plans(self) -> int:
        """m, the plans of every episode."""
        return self.observations.shape[2]

    def grouped(self, num_groups: int) -> PlanBatch:
        """The plans of a batch executed in one (1, B, m, ...) as K groups of n = B / K episodes each (execution
        order: episode i of group o at o n + i).

        :param num_groups: K
        :return: the plans as (K, n, m, ...)
        """

        def group(x: th.Tensor) -> th.Tensor:
            return x.reshape(num_groups, -1, *x.shape[2:])

        return PlanBatch(
            observations=group(self.observations),
            params=group(self.params),
            segment_returns=None if self.segment_returns is None else group(self.segment_returns),
            mask=None if self.mask is None else group(self.mask),
        )

    def executed_mask(self) -> th.Tensor:
        """(K, n, m) bool, the executed plans; raises before the plans have been executed."""
        if self.mask is None or self.segment_returns is None:
            raise RuntimeError("the plans have no results yet: execute them first")
        return self.mask

    def samples(self, alpha: float = 0.0, log_resp: th.Tensor | None = None) -> tuple[IterationBatch, th.Tensor]:
        """Every plan as one sample of its expert (:mod:`sb3_diskill.moe.replanning`, points 4-5).

        :param alpha: entropy scale of the responsibility terms in the targets
        :param log_resp: (K, n, m) log q_j of every plan (None: no responsibility terms, BBRL)
        :return: the samples (K, n m): observations as contexts, parameters, and the augmented returns-to-go
            ``G~_j`` as returns (the raw returns-to-go G_j where ``alpha`` is 0 or ``log_resp`` None), in the order
            episode-major (column i m + j: plan j of episode i); and the weights (K, n m) of
            :func:`~sb3_diskill.moe.replanning.plan_weights`
        """
        mask = self.executed_mask()
        assert self.segment_returns is not None  # executed_mask checked it
        num_groups, n, m = mask.shape
        targets = augmented_returns_to_go(self.segment_returns, mask, alpha, log_resp)  # (K, n, m)
        batch = IterationBatch(
            contexts=self.observations.reshape(num_groups, n * m, -1),
            params=self.params.reshape(num_groups, n * m, -1),
            returns=targets.reshape(num_groups, n * m),
        )
        return batch, plan_weights(mask.reshape(num_groups, n * m), dtype=targets.dtype)


@dataclass(frozen=True, kw_only=True, eq=False)  # eq: tensors have no single truth value
class IterationBatch:
    """The samples of one iteration: K groups (experts or components) of n episodes each.

    :param contexts: (K, n, dc) the sampled contexts, row o drawn for expert o
    :param params: (K, n, dtheta) one parameter vector per context, drawn from pi(theta|c,o)
    :param returns: (K, n) the episodes' returns (None until :meth:`with_returns`)
    :param plans: on a replanning task, the episodes' plans (then ``params`` are those of the first plans); None
        without replanning
    """

    contexts: th.Tensor  # (K, n, dc)
    params: th.Tensor  # (K, n, dtheta)
    returns: th.Tensor | None = None  # (K, n)
    plans: PlanBatch | None = None

    @property
    def num_groups(self) -> int:
        """K, the experts (or components) that sampled."""
        return self.contexts.shape[0]

    @property
    def samples_per_group(self) -> int:
        """n, the episodes of each expert."""
        return self.contexts.shape[1]

    def flat_contexts(self) -> th.Tensor:
        """(K*n, dc) the contexts in execution order: sample i of expert o at o*n + i."""
        return self.contexts.reshape(-1, self.contexts.shape[-1])

    def flat_params(self) -> th.Tensor:
        """(K*n, dtheta) the parameters in execution order."""
        return self.params.reshape(-1, self.params.shape[-1])

    def with_returns(self: SelfIterationBatch, returns: th.Tensor) -> SelfIterationBatch:
        """A copy that carries the executed returns.

        :param returns: (K*n,) or (K, n) in execution order
        :return: the batch with ``returns`` (K, n)
        """
        return dataclasses.replace(self, returns=returns.reshape(self.num_groups, self.samples_per_group))

    def executed_returns(self) -> th.Tensor:
        """(K, n) the returns; raises if the batch has not been executed yet."""
        if self.returns is None:
            raise RuntimeError("the batch has no returns yet: execute it and call with_returns first")
        return self.returns
