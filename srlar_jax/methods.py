"""The retraining methods and what each one switches on: the one place a method name is read.

SRL-AR and its ablations are one program with two switches (Eq. 2's auxiliary reward and
Eq. 3's KL to pi_pre); plain SAC is that program with both off. SeRO
(papers/sero-baseline-facts.md) has a dropout actor, the uncertainty reward and the
consolidation term, and a training phase of its own that records the variance map.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple


@dataclasses.dataclass(frozen=True)
class Method:
    """One retraining method's switches."""

    name: str
    aux_reward: bool
    """Adds Eq. 2's auxiliary reward, which trains the encoder of Eq. 1."""
    kl: bool
    """Adds Eq. 3's KL to pi_pre to the actor loss."""
    sero: bool = False
    """SeRO's dropout actor, u(s) and consolidation, with its own pi_pre (trained with
    `--phase train --retrain.method sero`)."""


_ALL = (Method("srlar", aux_reward=True, kl=True),
        Method("aux_only", aux_reward=True, kl=False),
        Method("kl_only", aux_reward=False, kl=True),
        Method("sero", aux_reward=False, kl=False, sero=True),
        Method("sac", aux_reward=False, kl=False))
METHODS: dict[str, Method] = {m.name: m for m in _ALL}
# The default method, whose program runs the methods of SRLAR_PROGRAM side by side
# (`--retrain.methods`).
DEFAULT = "srlar"
SRLAR_PROGRAM = tuple(m.name for m in _ALL if not m.sero)


class Plugin(NamedTuple):
    """What a method adds at the trainer's fixed points beside SRL-AR's program (retrain.py),
    as pure per-seed functions: its own state, a look at each collected chunk before the
    buffer insert, a term of the actor loss in retraining, metrics of each update's batch."""

    init: Callable[[], Any]  # () -> the method's state (RunState.sero)
    store: Callable[..., tuple]  # (state, sac_state, trs, key, prefill) -> (state, trs)
    actor_term: Any = None  # a sac.ActorTerm added in retraining, or None
    metrics: Callable[[Any], dict] = lambda batch: {}  # (batch) -> extra update metrics


# A method with nothing beyond SRL-AR's program (srlar, its ablations, plain SAC).
PLAIN = Plugin(init=lambda: None, store=lambda state, sac_state, trs, key, prefill: (state, trs))


_BETA = " beta "  # between a method and its beta in a block label


def block_labels(names, betas=None) -> tuple[str, ...]:
    """The label of each block of a retrain.methods run: its method's name, with " beta B" (its
    Eq. 3 beta, of `betas`: retrain.kl_betas, which a method given twice needs) where the run
    holds that method more than once."""
    names = list(names)
    betas = betas or [None] * len(names)
    return tuple(f"{m}{_BETA}{b:g}" if names.count(m) > 1 else m for m, b in zip(names, betas))


def label_parts(label: str) -> tuple[str, str]:
    """(method, its beta as the label writes it, or "") of a block label."""
    method, _, beta = label.partition(_BETA)
    return method, beta


def get(name: str) -> Method:
    """The method called `name`; a ValueError names the known ones."""
    try:
        return METHODS[name]
    except KeyError:
        raise ValueError(f"unknown method {name!r}: one of {', '.join(METHODS)}") from None


def is_sero(name: str) -> bool:
    """Whether `name` is SeRO, whose actor has dropout and whose pi_pre is its own."""
    return get(name).sero
