"""Policies to verify: a shieldkit run directory, a Stable-Baselines3 ``.zip``, or a lookup table.

Every loaded network policy becomes a :class:`VerifiedPolicy`: greedy ``act`` /
``q_values`` on float32 observations (N, obs_dim) plus the :class:`LinearChain`
that the bound propagation works on, checked equal to the network on random inputs.

SB3 archives are read without unpickling anything: ``policy.pth`` with
``torch.load(weights_only=True)`` from bytes, the architecture from the state dict's
layer shapes, and only plain JSON values of the ``data`` entry (its cloudpickled
blobs are never decoded; the activation is read from the readable ``repr`` SB3 writes
next to them).  Observation normalization (``VecNormalize``) is not supported.
"""

from __future__ import annotations

import io
import json
import re
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from shieldkit.synthesis.errors import ShieldkitError
from shieldkit.verify.bounds import BoundsError, LinearChain, chain_from_layers, network_to_chain


class PolicyFileError(ShieldkitError):
    """A policy file or run directory is missing, malformed or unsupported."""


@dataclass
class VerifiedPolicy:
    """A greedy policy with a bound-propagatable network (or an exact per-cell table).

    Attributes:
        name: where it came from (path or label).
        kind: "q" | "dueling" | "qr" | "actor-critic" | "sb3-dqn" | "sb3-ppo" | "table".
        obs_dim, n_actions: spaces the policy was built for.
        chain: the network as a LinearChain (None for a table policy).
        table: (cells,) int action per artifact cell (table policies only).
    """

    name: str
    kind: str
    obs_dim: int
    n_actions: int
    chain: LinearChain | None = None
    table: np.ndarray | None = None
    cell_of: object = None  # table policies: obs (N, d) → flat cell (N,)
    module: nn.Module | None = field(default=None, repr=False)
    info: dict = field(default_factory=dict)

    def q_values(self, obs: np.ndarray) -> np.ndarray:
        """(N, obs_dim) → (N, A) scores whose argmax is the action (logits for actor-critic)."""
        x = np.atleast_2d(np.asarray(obs, np.float32))
        if self.chain is None:
            a = self.act(x)
            return np.eye(self.n_actions)[a]
        with torch.no_grad():
            if self.module is not None:
                return self.module(torch.as_tensor(x)).double().numpy()
            return self.chain.forward(torch.as_tensor(x, dtype=torch.float32).double()).numpy()

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Greedy actions (N,) int (ties → lowest index, as torch/numpy argmax)."""
        x = np.atleast_2d(np.asarray(obs, np.float32))
        if self.chain is None:
            cells = self.cell_of(x)
            return np.where(cells >= 0, self.table[np.maximum(cells, 0)], 0).astype(np.int64)
        return np.argmax(self.q_values(x), axis=1)


class _QValues(nn.Module):
    """Adapter: a module with ``q_values`` called as ``forward``."""

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net

    def forward(self, x):
        return self.net.q_values(x)


def _check_chain(chain: LinearChain, module: nn.Module, obs_dim: int, where: str) -> None:
    """The chain must compute what the network computes (catches layout assumptions)."""
    g = torch.Generator().manual_seed(0)
    x = torch.randn(64, obs_dim, generator=g) * 0.5
    with torch.no_grad():
        ref = module(x).double()
    got = chain.forward(x.double())
    if ref.shape != got.shape or not torch.allclose(ref, got, rtol=1e-4, atol=1e-4):
        raise BoundsError(f"{where}: the rewritten network does not reproduce the network's outputs")


def policy_from_network(net: nn.Module, spec: dict, name: str = "network") -> VerifiedPolicy:
    """A CONTRACTS C network (``trunk`` + head, ``q_values``) with its policy.json spec."""
    net = net.eval()
    chain = network_to_chain(net, spec)
    mod = _QValues(net) if hasattr(net, "q_values") else net
    _check_chain(chain, mod, int(spec.get("obs_dim", chain.in_dim)), name)
    return VerifiedPolicy(name, str(spec.get("kind")), chain.in_dim, chain.out_dim, chain=chain,
                          module=mod, info={"spec": dict(spec)})


def table_policy(artifact, table: np.ndarray, name: str = "table") -> VerifiedPolicy:
    """A lookup policy: action ``table[cell(x)]`` (0 off the grid); checked exactly per cell."""
    table = np.asarray(table, np.int64)
    if table.shape != (artifact.grid.n_cells,):
        raise PolicyFileError(f"table policy: shape {table.shape}, expected ({artifact.grid.n_cells},)")
    return VerifiedPolicy(name, "table", artifact.state_dim, artifact.n_actions, table=table,
                          cell_of=artifact.cell_index)


# --------------------------------------------------------------------------- run directories


def load_run(run_dir: Path) -> VerifiedPolicy:
    """A shieldkit run directory through ``shieldkit.agents.policy.load_policy`` (CONTRACTS B, C)."""
    try:
        from shieldkit.agents.policy import load_policy
    except ImportError as exc:  # pragma: no cover - agents not installed
        raise PolicyFileError(f"policy '{run_dir}': shieldkit.agents.policy is not available ({exc})") from None
    gp = load_policy(run_dir)
    if getattr(gp, "residual", None):
        raise PolicyFileError(f"policy '{run_dir}': a residual policy (its actions are force corrections "
                              "added to the fuzzy controller) is not a plain greedy cart-pole policy; "
                              "verify supports direct discrete policies only")
    return policy_from_network(gp.network, dict(gp.spec), name=str(run_dir))


# --------------------------------------------------------------------------- Stable-Baselines3


_ACTIVATIONS = {"ReLU": nn.ReLU, "Tanh": nn.Tanh}


def _sb3_json(zf: zipfile.ZipFile, path: Path) -> dict:
    try:
        data = json.loads(zf.read("data").decode())
    except KeyError:
        raise PolicyFileError(f"policy '{path}': no 'data' entry; not a Stable-Baselines3 archive") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PolicyFileError(f"policy '{path}': 'data' entry is not JSON ({exc})") from None
    return data if isinstance(data, dict) else {}


def _activation_of(data: dict, default: str) -> str:
    """Activation named in policy_kwargs' readable repr (never the cloudpickled blob)."""
    pk = data.get("policy_kwargs")
    text = pk.get("activation_fn", "") if isinstance(pk, dict) else ""
    m = re.search(r"activation\.(\w+)'", str(text))
    name = m.group(1) if m else default
    if name not in _ACTIVATIONS:
        raise PolicyFileError(f"policy_kwargs.activation_fn: {name} is not supported (ReLU or Tanh)")
    return name


def _mlp(sd: dict, prefix: str, path: Path) -> list[nn.Linear]:
    """Linear layers ``prefix{i}.weight`` in index order, shapes chained."""
    idx = sorted({int(m.group(1)) for k in sd if (m := re.fullmatch(re.escape(prefix) + r"(\d+)\.weight", k))})
    lins, prev = [], None
    for i in idx:
        W, b = sd[f"{prefix}{i}.weight"], sd.get(f"{prefix}{i}.bias")
        if W.dim() != 2 or (prev is not None and W.shape[1] != prev):
            raise PolicyFileError(f"policy '{path}': layer {prefix}{i} has shape {tuple(W.shape)}, does not chain")
        lin = nn.Linear(W.shape[1], W.shape[0], bias=b is not None)
        with torch.no_grad():
            lin.weight.copy_(W)
            if b is not None:
                lin.bias.copy_(b)
        lins.append(lin)
        prev = W.shape[0]
    return lins


def load_sb3_zip(path: Path) -> VerifiedPolicy:
    """A Stable-Baselines3 DQN or PPO (MlpPolicy, discrete actions) ``.zip``."""
    path = Path(path)
    for sib in ("vecnormalize.pkl", "vec_normalize.pkl"):
        if (path.parent / sib).exists():
            raise PolicyFileError(
                f"policy '{path}': {sib} found next to it; observation normalization (VecNormalize) "
                "is not supported: the verifier bounds the network on raw observations"
            )
    try:
        with zipfile.ZipFile(path) as zf:
            names = set(zf.namelist())
            if "policy.pth" not in names:
                raise PolicyFileError(f"policy '{path}': no policy.pth inside; not a Stable-Baselines3 archive")
            data = _sb3_json(zf, path)
            raw = zf.read("policy.pth")
    except (zipfile.BadZipFile, OSError) as exc:
        raise PolicyFileError(f"policy '{path}': not a readable zip archive ({exc})") from None
    try:
        sd = torch.load(io.BytesIO(raw), map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling refusal is a bad file
        raise PolicyFileError(f"policy '{path}': policy.pth does not load with weights_only=True ({exc})") from None
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise PolicyFileError(f"policy '{path}': policy.pth is not a state dict of tensors")
    if any(k.startswith("mlp_extractor.shared_net") for k in sd):
        raise PolicyFileError(f"policy '{path}': shared actor-critic layers are not supported")
    if any(k.startswith("q_net.q_net.") for k in sd):
        kind, lins, act = "sb3-dqn", _mlp(sd, "q_net.q_net.", path), _activation_of(data, "ReLU")
    elif "action_net.weight" in sd:
        act = _activation_of(data, "Tanh")  # SB3's ActorCriticPolicy default
        lins = _mlp(sd, "mlp_extractor.policy_net.", path)
        head = nn.Linear(sd["action_net.weight"].shape[1], sd["action_net.weight"].shape[0])
        with torch.no_grad():
            head.weight.copy_(sd["action_net.weight"])
            head.bias.copy_(sd["action_net.bias"])
        kind, lins = "sb3-ppo", [*lins, head]
    else:
        raise PolicyFileError(f"policy '{path}': neither a DQN (q_net.q_net.*) nor a PPO (action_net) state dict")
    if not lins:
        raise PolicyFileError(f"policy '{path}': no linear layers found")
    mods: list[nn.Module] = []
    for lin in lins[:-1]:
        mods += [lin, _ACTIVATIONS[act]()]
    seq = nn.Sequential(*mods, lins[-1]).eval()
    last = lins[-1]
    chain = chain_from_layers(lins[:-1], last.weight.detach().double(), last.bias.detach().double(), act.lower())
    _check_chain(chain, seq, chain.in_dim, str(path))
    n_act = data.get("action_space", {}).get("n") if isinstance(data.get("action_space"), dict) else None
    if n_act is not None and int(n_act) != chain.out_dim:
        raise PolicyFileError(f"policy '{path}': action_space.n = {n_act} but the network has {chain.out_dim} outputs")
    return VerifiedPolicy(str(path), kind, chain.in_dim, chain.out_dim, chain=chain, module=seq,
                          info={"activation": act, "layers": [tuple(lin.weight.shape) for lin in lins]})


def load_any(policy: str | Path) -> VerifiedPolicy:
    """A run directory (has policy.json) or an SB3 ``.zip``; clear error otherwise."""
    p = Path(policy)
    if p.is_dir():
        if not (p / "policy.json").is_file():
            raise PolicyFileError(f"policy '{p}': a directory without policy.json is not a shieldkit run")
        return load_run(p)
    if p.is_file():
        if zipfile.is_zipfile(p):
            return load_sb3_zip(p)
        raise PolicyFileError(f"policy '{p}': not a run directory and not a Stable-Baselines3 .zip")
    raise PolicyFileError(f"policy '{p}': no such file or directory")


def check_spaces(policy: VerifiedPolicy, artifact) -> None:
    """Refuse a policy whose observation or action space does not fit the artifact."""
    if not artifact.discrete:
        raise PolicyFileError("artifact: verify needs a discrete-action artifact (greedy argmax policies)")
    if policy.obs_dim != artifact.state_dim:
        raise PolicyFileError(f"policy '{policy.name}': observation dimension {policy.obs_dim} != artifact "
                              f"state dimension {artifact.state_dim}")
    if policy.n_actions != artifact.n_actions:
        raise PolicyFileError(f"policy '{policy.name}': {policy.n_actions} actions != artifact's "
                              f"{artifact.n_actions}")
