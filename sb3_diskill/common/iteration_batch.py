"""One iteration's samples, carried between the phases of an algorithm's ``_iteration``.

Every black-box algorithm iterates the same way: sample contexts and one parameter vector for each (no simulation),
execute them all in one batch, then update from the returns. :class:`IterationBatch` holds what the sampling phase
drew and, after :meth:`IterationBatch.with_returns`, what the execution gave; the updates read it and change nothing
in it. Algorithms that need more of the sampling phase (Di-SkilL's env batch and old log-probabilities, SVSL's
components) subclass it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TypeVar

import torch as th

SelfIterationBatch = TypeVar("SelfIterationBatch", bound="IterationBatch")


@dataclass(frozen=True, kw_only=True, eq=False)  # eq: tensors have no single truth value
class IterationBatch:
    """The samples of one iteration: K groups (experts or components) of n episodes each.

    :param contexts: (K, n, dc) the sampled contexts, row o drawn for expert o
    :param params: (K, n, dtheta) one parameter vector per context, drawn from pi(theta|c,o)
    :param returns: (K, n) the episodes' returns (None until :meth:`with_returns`)
    """

    contexts: th.Tensor  # (K, n, dc)
    params: th.Tensor  # (K, n, dtheta)
    returns: th.Tensor | None = None  # (K, n)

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
