"""Exploration policies by name: where the finger moves next, and `make_explorer`, which builds one.

The policies are the paper's (Sec. IV-C) and its authors', each in the module of its kind:

* ``random``, ``not-go-back`` and ``edge`` (contour following): the scripted rules,
  `common.agents.scripted_explorers`;
* ``info-gain``: the move whose reading is expected to say most about the object under the
  discriminator, `common.agents.info_gain_explorer`;
* ``ppo``: a learned policy network, `common.agents.ppo_explorer`.

What every explorer offers (`act`, `reset`, `observe`) is `common.agents.explorer_base.Explorer`.
Each name is declared once, with its aliases, in `common.registry`; each class registers under its
`name` (`@registered`) when its module is imported, which this module does for all of them, and
`make_explorer` builds whichever a name or alias picks.
"""

from __future__ import annotations

from typing import Any

import torch

from common.agents.explorer_base import Explorer
from common.agents.info_gain_explorer import InfoGainExplorer
from common.agents.ppo_explorer import PPOExplorer
from common.agents.scripted_explorers import EdgeFollowerExplorer, NotGoBackExplorer, RandomExplorer
from common.registry import EXPLORERS, canonical_explorer_name

# Every explorer class, in the order common.registry declares their names: importing them here
# registers each before make_explorer looks a name up.
EXPLORER_CLASSES: tuple[type[Explorer], ...] = (RandomExplorer, NotGoBackExplorer, InfoGainExplorer,
                                                EdgeFollowerExplorer, PPOExplorer)


def make_explorer(name: str, num_envs: int, seed: int | None = None, discriminator: Any = None,
                  checkpoint: str | None = None, device: Any = "auto", deterministic: bool = True,
                  module: torch.nn.Module | None = None, escape_loops: bool | None = None) -> Explorer:
    """Build an explorer by its name or an alias (common/registry.py declares both: 'random-walk',
    'info', 'edge-follower' and 'tandem' also work).

    'info-gain' needs `discriminator`; 'ppo' needs `checkpoint` (an explorer checkpoint) or `module`
    (`escape_loops`: see PPOExplorer).
    """
    explorer_class = EXPLORERS.builder(canonical_explorer_name(name))
    return explorer_class.from_options(num_envs, seed, discriminator=discriminator, checkpoint=checkpoint,
                                       device=device, deterministic=deterministic, module=module,
                                       escape_loops=escape_loops)
