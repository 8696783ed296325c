"""Exploration policies by name: where the finger moves next, and `make_explorer`, which builds one.

The policies are the paper's (Sec. IV-C) and its authors', each in the module of its kind:

* ``random``, ``not-go-back`` and ``edge`` (contour following): the scripted rules,
  `common.agents.scripted_explorers`;
* ``info-gain``: the move whose reading is expected to say most about the object under the
  discriminator, `common.agents.info_gain_explorer`;
* ``ppo``: a learned policy network, `common.agents.ppo_explorer`.

What every explorer offers (`act`, `reset`, `observe`) is `common.agents.explorer_base.Explorer`.
Each name is declared once, with its aliases and the class that builds it ("module:Class"), in
`common.registry`; `make_explorer` builds whichever a name or alias picks, importing the class's
module the first time it is asked for, so that building a scripted rule never loads the others.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from common.agents.explorer_base import Explorer
from common.registry import EXPLORERS, canonical_explorer_name

if TYPE_CHECKING:
    import torch


def make_explorer(name: str, num_envs: int, seed: int | None = None, discriminator: Any = None,
                  checkpoint: str | None = None, device: Any = "auto", deterministic: bool = True,
                  module: torch.nn.Module | None = None, escape_loops: bool | None = None) -> Explorer:
    """Build an explorer by its name or an alias (common/registry.py declares both: 'random-walk',
    'info', 'edge-follower' and 'tandem' also work).

    'info-gain' needs `discriminator`; 'ppo' needs `checkpoint` (an explorer checkpoint) or `module`
    (`escape_loops`: see PPOExplorer).
    """
    canonical = canonical_explorer_name(name)
    explorer_class = EXPLORERS.builder(canonical)
    # The actors and guests tell explorers apart by `name`: a class declared under another one
    # would build, and then be taken for the wrong explorer.
    if not (isinstance(explorer_class, type) and issubclass(explorer_class, Explorer)
            and explorer_class.name == canonical):
        raise TypeError(f"explorer {canonical!r} is declared to be built by {EXPLORERS.entry(canonical).builds!r}, "
                        f"which must be an Explorer subclass with name = {canonical!r}; it is {explorer_class!r}"
                        + (f" with name = {explorer_class.name!r}" if hasattr(explorer_class, "name") else ""))
    return explorer_class.from_options(num_envs, seed, discriminator=discriminator, checkpoint=checkpoint,
                                       device=device, deterministic=deterministic, module=module,
                                       escape_loops=escape_loops)
