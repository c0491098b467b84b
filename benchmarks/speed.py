"""ERSAC vs stock SAC (or another expanded algorithm vs its base), time per env step, side by side in one run.

    python benchmarks/speed.py                        # Hopper-v5, 100k stored transitions
    python benchmarks/speed.py --base crossq --steps 60 --chunk 30 --part-repeats 5   # ER-CrossQ vs CrossQ (also td3, tqc)
    python benchmarks/speed.py --fill 1000000 --buffer-size 1000000   # glibc's mmap threshold pinned (--mmap-threshold)
    python benchmarks/speed.py --device cuda
    python benchmarks/speed.py --fill 95000 --fill-from run/Hopper-v5.zip   # a real run's memory, not random actions
    python benchmarks/speed.py --retrieval-only --sizes 10000 100000 1000000   # the memory alone, per size
    python benchmarks/speed.py --resident-only --fill 1000000 --buffer-size 1000000   # resident memory alone

Both agents get the same settings (paper Table 2: batch 256, 256-256 networks, lr 1e-3,
ent_coef auto_0.1; CrossQ: its own 2048-2048 critics and policy delay 3) and the same pre-filled
buffer (random-action transitions of the task, or with ``--fill-from`` the transitions in the memory of a
saved ERSAC model: a real training run's states), so the memory is as full as late in training. Then they
train in alternating chunks of env steps, so that machine drift hits both alike; the figure is env steps per
second over all chunks.
After the timed chunks it prices the parts of one env step for each agent (acting, storing the
transition, acting then storing that state as training does, sampling a batch, one gradient step on a
batch sampled beforehand), alternating the agents. Last, the resident memory of each agent: a fresh process
per agent builds it and fills it with ``--fill`` random-action transitions streamed from the env, and reports
its resident set (``VmRSS``; ``VmHWM`` for the peak), so that only Python, torch, the env and that agent are
in it, as in a process that trains the agent.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import json
import platform
import resource
import subprocess
import sys
import time
from collections.abc import Iterable, Iterator, Sequence

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import SAC, TD3
from stable_baselines3.common.env_util import make_vec_env

import sb3_ersac
from sb3_ersac.common.memory import EpisodicMemory

# --base: (base class, expanded class name in sb3_ersac, the settings of both beyond the shared ones)
PAIRS = {
    "sac": (lambda: SAC, "ERSAC", dict(ent_coef="auto_0.1", policy_kwargs=dict(net_arch=[256, 256]))),
    "td3": (lambda: TD3, "ERTD3", dict(policy_kwargs=dict(net_arch=[256, 256]))),
    "tqc": (lambda: __import__("sb3_contrib").TQC, "ERTQC", dict(policy_kwargs=dict(net_arch=[256, 256]))),
    "crossq": (
        lambda: __import__("sb3_contrib").CrossQ,
        "ERCrossQ",
        dict(policy_delay=3, policy_kwargs=dict(net_arch=dict(pi=[256, 256], qf=[2048, 2048]))),
    ),
}


def stream_random_transitions(env_id: str, n: int, seed: int) -> Iterator[tuple[np.ndarray, ...]]:
    """``n`` transitions of random actions, one at a time, as SB3's buffer stores them: ``(obs, next_obs,
    action, reward, done, truncated)``."""
    env = make_vec_env(env_id, n_envs=1, seed=seed)
    env.action_space.seed(seed)
    obs = env.reset()
    for _ in range(n):
        action = np.array([env.action_space.sample()])
        next_obs, reward, done, infos = env.step(action)
        real_next = infos[0]["terminal_observation"][None] if done[0] else next_obs
        yield obs, real_next, action, reward, done, np.array([infos[0].get("TimeLimit.truncated", False)])
        obs = next_obs


TRANSITION_FIELDS = ("obs", "next_obs", "action", "reward", "done", "truncated")


def random_transitions(env_id: str, n: int, seed: int) -> dict[str, np.ndarray]:
    """``n`` transitions of random actions, stored as SB3's buffer stores them."""
    out: dict[str, list[np.ndarray]] = {key: [] for key in TRANSITION_FIELDS}
    for transition in stream_random_transitions(env_id, n, seed):
        for key, value in zip(TRANSITION_FIELDS, transition):
            out[key].append(np.array(value))
    return {key: np.stack(value) for key, value in out.items()}


def saved_transitions(path: str, env_id: str) -> dict[str, np.ndarray]:
    """The transitions in the memory of a saved ERSAC model (``model.zip``), oldest first, as SB3's buffer stores
    them: a real training run's states, for pricing the parts on the memory that training builds.

    The memory keeps no terminal next state: an episode's last transition has its own state there. Its episode
    ends count as terminations (none as time-limit truncations)."""
    memory = sb3_ersac.ERSAC.load(path, device="cpu").retrieval.memory
    obs_dim = int(np.prod(gym.make(env_id).observation_space.shape))
    if memory.obs_dim != obs_dim:
        raise ValueError(f"{path} holds {memory.obs_dim}-d states, {env_id} has {obs_dim}: pass the model's --env.")
    if memory.n_columns != 1:
        raise ValueError(f"{path} was trained with {memory.n_columns} envs; --fill-from reads a memory of one env.")
    rows = memory.n_rows_written
    episode, step = memory.episode[:rows, 0], memory.step[:rows, 0]
    order = np.lexsort((step, episode))  # episodes are numbered as they start: oldest first, around the ring
    obs = memory.observations[:rows, 0][order]
    episode = episode[order]
    last = np.append(episode[1:] != episode[:-1], True)
    next_obs = np.where(last[:, None], obs, np.roll(obs, -1, axis=0))
    columns = dict(
        obs=obs, next_obs=next_obs, action=memory.actions[:rows, 0][order],
        reward=memory.rewards[:rows, 0][order], done=last, truncated=np.zeros_like(last),
    )  # fmt: skip
    return {key: value[:, None] for key, value in columns.items()}  # (n, n_envs=1, ...), as random_transitions


def prefill(model, data: dict[str, np.ndarray] | Iterable[tuple[np.ndarray, ...]]) -> float:
    """Add the transitions (a dict of stacked arrays, or a stream of them) to the model's buffer; returns the
    seconds it took."""
    start = time.perf_counter()
    buffer = model.replay_buffer
    memory = getattr(buffer, "memory", None)
    context = memory.deferred_cache_updates() if memory is not None else contextlib.nullcontext()
    rows = zip(*(data[key] for key in TRANSITION_FIELDS)) if isinstance(data, dict) else data
    with context:
        for obs, next_obs, action, reward, done, truncated in rows:
            infos = [{"TimeLimit.truncated": bool(truncated[0])}]
            buffer.add(obs, next_obs, action, reward, done, infos)
    return time.perf_counter() - start


def resident_mb(field: str = "VmRSS") -> float:
    """This process's resident set now (``VmRSS``) or at its peak (``VmHWM``), in MiB; the peak where ``/proc``
    is missing."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def resident_memory_of(name: str, args: argparse.Namespace) -> dict[str, float]:
    """The resident memory of a process that builds one agent and fills it with ``args.fill`` random-action
    transitions, streamed, so that nothing but Python, torch, the env and the agent is resident: what a process
    training that agent alone holds (the figure of the resident-memory target). In MiB, now and at the peak."""
    model = make_agent(name, args)
    prefill(model, stream_random_transitions(args.env, args.fill, args.seed))
    return {"rss_mb": resident_mb(), "peak_rss_mb": resident_mb("VmHWM")}


def resident_memory(names: Sequence[str], args: argparse.Namespace, threshold: int) -> dict[str, float]:
    """:func:`resident_memory_of` each agent, each in a fresh process (one at a time), with the same settings."""
    settings = json.dumps(vars(args) | {"mmap_threshold": threshold})
    figures = {}
    for name in names:
        command = [sys.executable, __file__, "--resident-of", name, "--settings", settings]
        done = subprocess.run(command, capture_output=True, text=True, check=False)
        if done.returncode != 0:
            raise RuntimeError(f"measuring the resident memory of {name} failed:\n{done.stderr[-3000:]}")
        child = json.loads(done.stdout.strip().splitlines()[-1])
        figures[f"{name}_rss_mb"], figures[f"{name}_peak_rss_mb"] = child["rss_mb"], child["peak_rss_mb"]
    base, expanded = names
    figures["rss_ratio"] = figures[f"{expanded}_rss_mb"] / figures[f"{base}_rss_mb"]
    return figures


def memory_mb(memory: EpisodicMemory) -> float:
    """MiB of the arrays the memory holds itself: keys, episodes, lists and the trees' nodes in use, not the replay
    buffer's arrays it reads. A tree's spare room for later nodes is left out: its pages are not touched until a
    node is created there, so it holds no resident memory (:meth:`~sb3_ersac.common.knn.KeyTree._allocate`)."""
    arrays = [memory.episodes.episode, memory.episodes.step, memory.episodes.episode_return, *memory.key_tables.values()]
    for lists in memory.lists.values():
        arrays += [lists.index, lists.bound, lists.bound_slot]
    for tree in memory.trees.values():
        arrays += [tree.node_of, tree.position, tree.ball]
        arrays += [nodes[: tree.n_nodes] for nodes in (tree.lo, tree.hi, tree.child, tree.parent, tree.count)]
        arrays += [tree.members[: tree.n_nodes], tree.reach[: tree.n_nodes]]
    if not memory.transitions.bound:
        arrays += [memory.transitions.observations, memory.transitions.actions, memory.transitions.rewards]
    # a tree's balls are its lists' bounds: count each buffer once
    unique = {array.__array_interface__["data"][0]: array for array in arrays}
    return sum(array.nbytes for array in unique.values()) / 2**20


def time_parts(
    models: dict, batch_size: int, fresh: dict[str, np.ndarray], repeats: int = 100, rounds: int = 3
) -> dict[str, float]:
    """Milliseconds per call of what one env step costs each model, after the timed run: acting on one
    observation, storing one transition, acting then storing that state, sampling a batch, and one gradient
    step on a batch sampled beforehand.

    Acting and storing use ``fresh`` transitions (of the same env, not stored before), each stored once and in
    order, as training stores them: rewriting stored rows would pile up copies of the same keys, whose ties
    at the K-th send every search through the slow tie path (it tripled the store figure).
    Models alternate within each round; the figure is the median over rounds."""
    times: dict[str, list[float]] = {}

    def timed(name: str, call, n: int = repeats) -> None:
        start = time.perf_counter()
        for i in range(n):
            call(i)
        times.setdefault(name, []).append((time.perf_counter() - start) / n * 1e3)

    cursor = dict.fromkeys(models, 0)  # the next fresh row each model stores: both store the same sequence
    for _ in range(rounds):
        for name, model in models.items():
            buffer = model.replay_buffer

            def store(i: int, name=name, buffer=buffer) -> None:
                row = cursor[name] % len(fresh["obs"])
                cursor[name] += 1
                infos = [{"TimeLimit.truncated": bool(fresh["truncated"][row][0])}]
                buffer.add(
                    fresh["obs"][row], fresh["next_obs"][row], fresh["action"][row],
                    fresh["reward"][row], fresh["done"][row], infos,
                )  # fmt: skip

            def act_then_store(i: int, name=name, model=model, store=store) -> None:
                model.predict(fresh["obs"][cursor[name] % len(fresh["obs"])])
                store(i)

            def act(i: int, name=name, model=model) -> None:  # states the model has not stored yet
                model.predict(fresh["obs"][(cursor[name] + i) % len(fresh["obs"])])

            timed(f"{name}_act_ms", act)
            timed(f"{name}_store_ms", store)
            # as in training: the write stores the state just acted on
            timed(f"{name}_act_store_ms", act_then_store)
            timed(f"{name}_sample_ms", lambda i, buffer=buffer: buffer.sample(batch_size))
            # the gradient step on one batch sampled beforehand, so that no retrieval is in its figure
            batch = buffer.sample(batch_size)
            buffer.sample = lambda *args, batch=batch, **kwargs: batch
            try:
                timed(f"{name}_update_ms", lambda i, model=model: model.train(gradient_steps=1, batch_size=batch_size))
            finally:
                del buffer.sample  # the instance attribute: the buffer's own method again
    return {name: float(np.median(values)) for name, values in times.items()}


def make_agent(name: str, args: argparse.Namespace, buffer_size: int | None = None):
    """The pair's base (``args.base``) or expanded agent, with the shared settings."""
    base_class, expanded_name, settings = PAIRS[args.base]
    shared = dict(
        learning_rate=1e-3,
        buffer_size=args.buffer_size if buffer_size is None else buffer_size,
        learning_starts=args.learning_starts,
        batch_size=args.batch_size,
        device=args.device,
        seed=args.seed,
        # a fresh dict each time: SB3 writes into policy_kwargs
        **{key: dict(value) if isinstance(value, dict) else value for key, value in settings.items()},
    )
    if name == args.base:
        return base_class()("MlpPolicy", args.env, **shared)
    return getattr(sb3_ersac, expanded_name)("MlpPolicy", args.env, eta=args.eta, **shared)


def agent_names(args: argparse.Namespace) -> tuple[str, str]:
    return args.base, PAIRS[args.base][1].lower()


def build_agents(args: argparse.Namespace) -> dict:
    """Both agents of the pair, after a small pair built once for the one-off costs (torch's first layers, the
    env's first build, the kernels)."""
    for name in agent_names(args):
        make_agent(name, args, buffer_size=10)
    return {name: make_agent(name, args) for name in agent_names(args)}


def train_benchmark(args: argparse.Namespace) -> dict:
    saved = saved_transitions(args.fill_from, args.env) if args.fill_from else None
    if saved is not None:
        data = {key: value[: args.fill] for key, value in saved.items()}
    else:
        data = random_transitions(args.env, args.fill, args.seed) if args.fill else None
    base, expanded = agent_names(args)
    models = build_agents(args)
    # transitions for pricing the parts: new keys, each stored once (two store timings in each of the rounds);
    # random ones from a seed the fill did not use, or the saved run's next ones after the fill
    part_rounds = 3
    n_fresh = part_rounds * 2 * args.part_repeats
    if saved is not None and len(saved["obs"]) < args.fill + n_fresh:
        raise ValueError(
            f"--fill-from {args.fill_from} holds {len(saved['obs'])} transitions: the fill takes {args.fill} and the "
            f"parts need {n_fresh} more. Pass --fill {max(0, len(saved['obs']) - n_fresh)} or less."
        )
    fill_seconds = {}
    for name, model in models.items():
        fill_seconds[name] = prefill(model, data) if data else 0.0
    if not args.from_scratch:
        for model in models.values():
            model.learn(args.chunk, reset_num_timesteps=False)  # warm-up: env reset, first updates
            model.learning_starts = 0
    seconds = {name: 0.0 for name in models}
    for _ in range(max(1, args.steps // args.chunk)):
        for name, model in models.items():
            start = time.perf_counter()
            model.learn(args.chunk, reset_num_timesteps=False)
            seconds[name] += time.perf_counter() - start
    steps = max(1, args.steps // args.chunk) * args.chunk
    if saved is not None:
        fresh = {key: value[args.fill : args.fill + n_fresh] for key, value in saved.items()}
    else:
        fresh = random_transitions(args.env, n_fresh, args.seed + 1)
    parts = time_parts(models, args.batch_size, fresh, repeats=args.part_repeats, rounds=part_rounds)
    memory = models[expanded].replay_buffer.memory
    result = {
        "env": args.env,
        "fill_from": args.fill_from,
        "gym_version": gym.__version__,
        "torch_version": th.__version__,
        "device": args.device,
        "threads": th.get_num_threads(),
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "stored_transitions": memory.n_slots,
        "buffer_size": args.buffer_size,
        "measured_env_steps": steps,
        "base": base,
        "expanded": expanded,
        f"{base}_steps_per_s": steps / seconds[base],
        f"{expanded}_steps_per_s": steps / seconds[expanded],
        "ratio": seconds[expanded] / seconds[base],
        "retrieval_ms_per_update": parts[f"{expanded}_sample_ms"] - parts[f"{base}_sample_ms"],
        "expanded_prefill_s": fill_seconds[expanded],
        "memory_mb": memory_mb(memory),
        "memory_reads_the_buffers_arrays": memory.transitions.bound,
        "benchmark_peak_rss_mb": resident_mb("VmHWM"),
        **parts,
    }
    return result


def time_memory(memory: EpisodicMemory, data: dict[str, np.ndarray], rng: np.random.Generator, batch: int) -> dict:
    """Milliseconds of each retrieval operation on a filled memory (state key; the write keeps both keys' lists)."""
    n = memory.n_slots
    slots = rng.integers(0, n, size=batch)
    episode, step = memory.slot_meta(slots)
    queries = memory.keys("state")[slots]
    obs = data["obs"][:, 0].astype(np.float32)
    act = data["action"][:, 0].astype(np.float32)
    rows = iter(range(10**9))

    def overwrite_one_row() -> None:
        i = next(rows) % n
        memory.write(i, obs[i : i + 1], act[i : i + 1], np.zeros(1), np.array([False]))

    operations = {
        "searched_batch_ms": lambda: memory.nearest(queries, "state", 2, episode, step),
        "cached_batch_ms": lambda: memory.slot_neighbors(slots, "state"),
        "write_with_list_upkeep_ms": overwrite_one_row,
        "act_query_ms": lambda: memory.nearest(queries[next(rows) % batch :][:1], "state", 2),
    }
    timings = {}
    for name, operation in operations.items():
        operation()
        repeats = 20 if name.startswith("searched") else 200
        start = time.perf_counter()
        for _ in range(repeats):
            operation()
        timings[name] = (time.perf_counter() - start) / repeats * 1e3
    return timings


def retrieval_benchmark(args: argparse.Namespace) -> dict:
    """The memory alone, on random-action transitions of the task (states as they come: trajectories), 10-d keys,
    K = 2, both keys' lists kept; filled under deferred updates (the bulk build), then timed."""
    rng = np.random.default_rng(args.seed)
    data = random_transitions(args.env, max(args.sizes), args.seed)
    obs_dim, action_dim = data["obs"].shape[-1], data["action"].shape[-1]
    results = {}
    for n in args.sizes:
        memory = EpisodicMemory(n, 1, obs_dim, action_dim, 10, n_neighbors=2, cached_keys=("state", "state_action"))
        obs = data["obs"][:n].astype(np.float32)
        act = data["action"][:n].astype(np.float32)
        ends = data["done"][:n]
        start = time.perf_counter()
        with memory.deferred_cache_updates():
            for i in range(n):
                memory.write(i, obs[i], act[i], np.zeros(1), ends[i])
        build = time.perf_counter() - start
        results[n] = {**time_memory(memory, data, rng, args.batch_size), "bulk_build_s": build, "memory_mb": memory_mb(memory)}
    return {"env": args.env, "threads": th.get_num_threads(), "batch_size": args.batch_size, "sizes": results}


def pin_mmap_threshold(size: int) -> bool:
    """Pin glibc's mmap threshold, as ``MALLOC_MMAP_THRESHOLD_`` does, so that freed blocks above ``size`` go back
    to the system. glibc's default raises the threshold to each large block freed, after which such blocks come
    from the heap, which grew here without bound: building the lists of a 300k memory left 5.9 GB resident
    (0.74 GB pinned at 1 MiB), and the 1M benchmark ran out of the machine's 24 GB. True where it was set."""
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:  # not glibc
        return False
    return bool(libc.mallopt(-3, size))  # -3: M_MMAP_THRESHOLD


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--buffer-size", type=int, default=100_000)
    parser.add_argument("--fill", type=int, default=100_000, help="transitions stored before timing")
    parser.add_argument(
        "--fill-from", default=None, help="a saved ERSAC model.zip: fill with the transitions of its memory, not random ones"
    )
    parser.add_argument("--steps", type=int, default=2000, help="timed env steps per algorithm")
    parser.add_argument("--chunk", type=int, default=250, help="env steps per alternating chunk")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--learning-starts", type=int, default=1000)
    parser.add_argument("--eta", type=float, default=0.5)
    parser.add_argument("--base", choices=sorted(PAIRS), default="sac", help="compare ER<base> with <base>")
    parser.add_argument(
        "--part-repeats", type=int, default=100, help="calls per round when pricing the parts (CrossQ's 2048-wide critics: 5)"
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--from-scratch",
        action="store_true",
        help="no warm-up and learning_starts kept: the timed steps are a whole short training run (use with --fill 0)",
    )
    parser.add_argument("--retrieval-only", action="store_true")
    parser.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000, 1_000_000])
    parser.add_argument(
        "--mmap-threshold",
        type=int,
        default=None,
        help="pin glibc's mmap threshold at this many bytes (0: glibc's default; default: 1 MiB from 300 000 stored keys)",
    )
    parser.add_argument("--no-resident", action="store_true", help="skip the resident-memory processes")
    parser.add_argument(
        "--resident-only", action="store_true", help="only the resident memory of each agent (not timed: any load will do)"
    )
    # the child of resident_memory: which agent, and the parent's whole namespace as JSON
    parser.add_argument("--resident-of", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--settings", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    return parser


def benchmark(args: argparse.Namespace, threshold: int) -> dict:
    """The result of the benchmark the arguments ask for."""
    if args.resident_only:
        base, expanded = agent_names(args)
        result: dict = {"env": args.env, "stored_transitions": min(args.fill, args.buffer_size), "base": base}
        result |= {"expanded": expanded, "buffer_size": args.buffer_size, **resident_memory((base, expanded), args, threshold)}
    else:
        result = retrieval_benchmark(args) if args.retrieval_only else train_benchmark(args)
    if not (args.retrieval_only or args.no_resident or args.resident_only):
        result.update(resident_memory(agent_names(args), args, threshold))
    return result


def main() -> None:
    args = build_parser().parse_args()
    if args.resident_of is not None:
        args = argparse.Namespace(**{**json.loads(args.settings), "resident_of": args.resident_of})
    th.set_num_threads(args.threads)
    largest = max(args.sizes) if args.retrieval_only else args.fill
    threshold = args.mmap_threshold if args.mmap_threshold is not None else (1 << 20 if largest >= 300_000 else 0)
    pinned = threshold > 0 and pin_mmap_threshold(threshold)
    if args.resident_of is not None:
        print(json.dumps(resident_memory_of(args.resident_of, args)))
        return

    result = benchmark(args, threshold)
    result["mmap_threshold"] = threshold if pinned else None
    if args.json or args.resident_only:
        print(json.dumps(result))
        return
    print_result(result, args.retrieval_only)


def print_result(result: dict, retrieval_only: bool) -> None:
    if retrieval_only:
        for n, row in result["sizes"].items():
            print(f"N={n:>8}: " + ", ".join(f"{k} {v:.3f}" for k, v in row.items()))
        return
    print(
        f"{result['env']}, {result['stored_transitions']} stored transitions, device {result['device']}, "
        f"{result['threads']} torch thread(s), {result['measured_env_steps']} timed steps each"
    )
    names = (result["base"], result["expanded"])
    for name in names:
        print(f"{name:<9} {result[f'{name}_steps_per_s']:.1f} env steps/s   sample {result[f'{name}_sample_ms']:.2f} ms")
    print(f"ratio {names[1]}/{names[0]} time per env step: {result['ratio']:.3f}")
    print("ms per call          act   store  act+store  sample  gradient step (on a sampled batch)")
    for name in names:
        print(
            f"  {name:<6} {result[f'{name}_act_ms']:>13.2f} {result[f'{name}_store_ms']:>7.2f} "
            f"{result[f'{name}_act_store_ms']:>10.2f} {result[f'{name}_sample_ms']:>7.2f} {result[f'{name}_update_ms']:>8.2f}"
        )
    print(
        f"retrieval per update: {result['retrieval_ms_per_update']:.2f} ms; memory {result['memory_mb']:.1f} MB; "
        f"{names[1]} prefill {result['expanded_prefill_s']:.1f} s"
    )
    if "rss_ratio" in result:
        print(
            f"resident memory of a process with one agent, built and filled: {names[0]} "
            f"{result[f'{names[0]}_rss_mb']:.0f} MiB, {names[1]} {result[f'{names[1]}_rss_mb']:.0f} MiB, "
            f"ratio {result['rss_ratio']:.3f}"
        )


if __name__ == "__main__":
    main()
