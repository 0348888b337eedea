"""The one place that runs a stage's units: in this process, on Dask, or one shard of N.

Every stage that loops over independent units (extract: images, match: pairs, lift_db:
database images, localize: queries) gets its units and settings, skips what its output already
holds, and hands the rest here (:func:`run` for stages writing HDF5 part files, :func:`imap`
for localization, whose small per-query results the caller journals)::

    run(work, todo, store, ExecutorConfig(kind="dask", workers=2), desc="extract", unit="img")

* ``work`` is a picklable callable, ``work(units) -> iterable of (entry name, entry)``. It holds
  paths and settings only, never arrays: a worker reads its inputs from the files itself, and
  builds a model once per process (:func:`cached`).
* ``store`` is the stage's :class:`~gluestick_loc.utils.h5.H5Store`; its ``close()`` merges.

Executors (``ExecutorConfig.kind``):

``local`` (default)
    a loop in this process with a tqdm bar; entries are buffered into the store's part files.
``dask``
    chunks of ``chunk_size`` units become tasks on a ``distributed.LocalCluster`` of ``workers``
    processes (``threads_per_worker`` torch threads each), or on the existing cluster at
    ``scheduler`` (whose workers must have this package installed and see the same paths). A
    task writes its entries into one part file of the store and returns only their names. A
    worker killed mid-task loses that task alone: the scheduler runs it again elsewhere, and as
    a part file is whole or absent and units are deterministic, the merged output is the one an
    undisturbed run writes. A scheduler that does not answer within ``connect_timeout`` seconds
    is an error before anything is written.

``shard="I/N"`` (either executor) keeps only the units whose name hashes (CRC-32) to I modulo
N: slices that are deterministic, disjoint, independent of order and of what other shards did.
A shard leaves its part files; a final run without a shard computes whatever is still missing
and merges. This is what a SLURM job array or a ``for`` loop over machines uses.

Config: the ``executor`` section of a stage or pipeline config holds the same keys
(``kind``, ``workers``, ``threads_per_worker``, ``scheduler``, ``shard``, ``chunk_size``,
``connect_timeout``); the CLIs' ``--executor``, ``--workers``, ``--scheduler``, ``--shard``
override it. A LocalCluster starts at most :func:`max_workers` workers (2 per CPU, a warning
above), each with the machine's memory divided among them (:func:`memory_per_worker`, logged).
"""

from __future__ import annotations

import atexit
import json
import logging
import os
import resource
import time
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence

from tqdm import tqdm

from .utils.h5 import H5Store, parse_shard, write_part

logger = logging.getLogger(__name__)
KINDS = ("local", "dask")


class SchedulerError(ConnectionError):
    """The Dask scheduler of ``--scheduler`` cannot be reached, or Dask is not installed."""


@dataclass
class ExecutorConfig:
    """How a stage runs its units (see the module doc)."""

    kind: str = "local"
    workers: int = 2  # LocalCluster worker processes (kind dask without a scheduler)
    threads_per_worker: int = 1  # torch threads per Dask worker process
    scheduler: str | None = None  # address of an existing Dask cluster, e.g. tcp://10.0.0.5:8786
    shard: str | None = None  # "I/N": only the I-th (0-based) of N deterministic slices
    chunk_size: int = 8  # units per Dask task (one part file each)
    connect_timeout: float = 10.0  # seconds to wait for --scheduler

    @classmethod
    def make(cls, conf: "ExecutorConfig | Mapping[str, Any] | None" = None, **overrides) -> "ExecutorConfig":
        from .config import merge_options

        base = merge_options(cls, conf, "executor options")
        out = cls(**{**asdict(base), **{k: v for k, v in overrides.items() if v is not None}})
        if out.scheduler:
            out.kind = "dask"
        if out.kind not in KINDS:
            raise ValueError(f"executor kind must be one of {KINDS}, got {out.kind!r}")
        if int(out.workers) < 1 or int(out.threads_per_worker) < 1 or int(out.chunk_size) < 1:
            raise ValueError(f"executor workers, threads_per_worker and chunk_size must be >= 1, got "
                             f"{out.workers}, {out.threads_per_worker}, {out.chunk_size}")
        parse_shard(out.shard)  # refuse a bad shard before any work
        if out.kind == "dask" and not out.scheduler:
            cap = max_workers()
            if int(out.workers) * int(out.threads_per_worker) > cap:
                workers = max(1, cap // int(out.threads_per_worker))
                if (out.workers, out.threads_per_worker) not in _WARNED:
                    _WARNED.add((out.workers, out.threads_per_worker))
                    logger.warning("executor.workers=%s x threads_per_worker=%s is more than %d (%d per CPU this "
                                   "process may use): starting %d workers (the cap, see gluestick_loc.executors).",
                                   out.workers, out.threads_per_worker, cap, WORKERS_PER_CPU, workers)
                out.workers = workers
        return out

    @property
    def shard_spec(self) -> tuple[int, int] | None:
        return parse_shard(self.shard)


WORKERS_PER_CPU = 2  # the cap of LocalCluster workers x threads, per CPU
_WARNED: set = set()


def max_workers() -> int:
    """The most LocalCluster worker processes (times their threads) started: ``WORKERS_PER_CPU``
    per CPU this process may run on (``os.sched_getaffinity``, e.g. a job's allocation). More
    would only contend for the same cores, each with its own model and memory."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cpus = os.cpu_count() or 1
    return WORKERS_PER_CPU * max(1, cpus)


def memory_per_worker(workers: int) -> int:
    """Bytes of memory each of ``workers`` LocalCluster workers may use: the machine's memory
    shared equally (Dask pauses a worker at 80 % and restarts it at 95 % of it)."""
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        total = 8 << 30
    return int(total // max(1, int(workers)))


def from_conf(conf, executor=None, **overrides) -> ExecutorConfig:
    """The executor settings of a stage: ``executor`` (argument) over ``conf.executor``."""
    if executor is None and conf is not None and hasattr(conf, "get"):
        executor = conf.get("executor")
    return ExecutorConfig.make(executor, **overrides)  # a mapping or DictConfig: config.merge_options


# ----------------------------------------------------------------------------- CLI


def add_cli_options(parser) -> None:
    g = parser.add_argument_group("execution (see gluestick_loc.executors)")
    g.add_argument("--executor", choices=KINDS, help="local loop (default) or Dask")
    g.add_argument("--workers", type=int, help="Dask LocalCluster worker processes (default 2)")
    g.add_argument("--scheduler", help="address of an existing Dask scheduler (implies --executor dask)")
    g.add_argument("--shard", help="I/N: process only the I-th (0-based) of N slices and leave part files; "
                                   "a final run without --shard merges")


def cli_overrides(args) -> dict:
    return {"kind": args.executor, "workers": args.workers, "scheduler": args.scheduler, "shard": args.shard}


# ----------------------------------------------------------------------------- units


def unit_key(unit) -> str:
    return unit if isinstance(unit, str) else "/".join(map(str, unit))


def select_shard(units: Sequence, shard: tuple[int, int] | str | None,
                 key: Callable[[Any], str] = unit_key) -> list:
    """The units of shard (i, n): those whose key's CRC-32 is i modulo n (all when no shard)."""
    spec = parse_shard(shard)
    if spec is None:
        return list(units)
    i, n = spec
    return [u for u in units if zlib.crc32(key(u).encode()) % n == i]


_MODELS: dict[tuple[str, str], Any] = {}


def cached(kind: str, conf: Mapping, build: Callable[[Any], Any]) -> Any:
    """``build(conf)`` once per process and settings (a worker keeps its model between tasks)."""
    key = (kind, json.dumps(conf, sort_keys=True, default=str))
    if key not in _MODELS:
        _MODELS[key] = build(conf)
    return _MODELS[key]


def peak_rss_mb() -> float:
    """Peak resident memory (MB) of this process so far, plus the largest of its finished child
    processes (the LSD helper interpreter): an upper bound of what one worker needed at once."""
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    child = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return (own + child) / 1024.0


@dataclass
class RunStats:
    """What :func:`run` did: units done, seconds, and peak RSS (MB) of each process that worked."""

    units: int = 0
    seconds: float = 0.0
    peak_rss_mb: dict[str, float] = field(default_factory=dict)  # "pid" -> MB


# ----------------------------------------------------------------------------- Dask


_CLIENTS: dict[tuple, Any] = {}
# The scheduler of a LocalCluster serves HTTP (health, metrics) even without a dashboard, by
# default on 8787: a free port instead, since 8787 may be another cluster's.
FREE_HTTP_PORT = {"dashboard_address": ":0"}


def _import_distributed():
    try:
        import distributed
    except ImportError as err:
        raise SchedulerError("The dask executor needs dask[distributed]: pip install 'gluestick_loc[dask]'") from err
    return distributed


def _client_key(conf: ExecutorConfig) -> tuple:
    if conf.scheduler:
        return ("scheduler", conf.scheduler)
    return ("local", int(conf.workers), int(conf.threads_per_worker))


def get_client(conf: ExecutorConfig):
    """A Dask client for ``conf`` (one per process and settings, reused by later stages)."""
    distributed = _import_distributed()
    key = _client_key(conf)
    client = _CLIENTS.get(key)
    if client is not None and client.status == "running":
        return client
    if conf.scheduler:
        try:
            client = distributed.Client(conf.scheduler, timeout=float(conf.connect_timeout), set_as_default=False)
        except Exception as err:  # OSError, TimeoutError, ValueError for a malformed address
            raise SchedulerError(f"No Dask scheduler answers at {conf.scheduler!r} within {conf.connect_timeout:g} s "
                                 f"({type(err).__name__}: {err}). Nothing was written.") from None
        workers = client.scheduler_info().get("workers", {})
        if not workers:
            logger.warning("The Dask scheduler at %s has no workers (none joined, or it refused them): the tasks "
                           "wait until a worker joins.", conf.scheduler)
        else:
            limits = [w.get("memory_limit") or 0 for w in workers.values()]
            logger.info("Dask scheduler %s: %d workers, %.1f GB of memory each (least).", conf.scheduler,
                        len(workers), min(limits) / 1e9)
    else:
        memory = memory_per_worker(conf.workers)
        cluster = distributed.LocalCluster(n_workers=int(conf.workers), threads_per_worker=1, processes=True,
                                           dashboard_address=None, scheduler_kwargs=FREE_HTTP_PORT,
                                           silence_logs=logging.ERROR, memory_limit=memory)
        client = distributed.Client(cluster, set_as_default=False)
        logger.info("Started a Dask LocalCluster of %d worker processes, %.1f GB of memory each.", conf.workers,
                    memory / 1e9)
    _CLIENTS[key] = client
    return client


def disconnect(conf: ExecutorConfig) -> None:
    """Close this process's client of ``conf`` (and the LocalCluster it started), if any: e.g.
    before the cluster at ``conf.scheduler`` goes away."""
    client = _CLIENTS.pop(_client_key(conf), None)
    if client is not None:
        _close(client)


def shutdown() -> None:
    """Close the Dask clients (and LocalClusters) this process started."""
    while _CLIENTS:
        _close(_CLIENTS.popitem()[1])


def _close(client) -> None:
    cluster = client.cluster
    try:
        client.close()
        if cluster is not None:
            cluster.close()
    except Exception as err:  # closing at exit must not raise
        logger.debug("Closing a Dask client: %s", err)


atexit.register(shutdown)


def _run_chunk(work, units: list, digests: Mapping[str, str], parts_dir: str, threads: int) -> dict:
    """A Dask task: compute ``units`` and write them as one part file. Returns names, not arrays."""
    import torch

    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    t0 = time.perf_counter()
    entries = dict(work(units))
    write_part(parts_dir, entries, digests)
    return {"names": list(entries), "seconds": time.perf_counter() - t0, "pid": os.getpid(),
            "peak_rss_mb": peak_rss_mb()}


def connect(conf: ExecutorConfig) -> None:
    """Check an existing scheduler answers (before a stage creates any file)."""
    if conf.kind == "dask" and conf.scheduler:
        get_client(conf)


# ----------------------------------------------------------------------------- run


def run(work: Callable[[list], Iterable[tuple[str, Mapping]]], units: Sequence, store: H5Store,
        conf: ExecutorConfig | None = None, desc: str = "units", unit: str = "unit",
        digests: Mapping[str, str] | None = None, key: Callable[[Any], str] = unit_key) -> RunStats:
    """Compute ``units`` with ``work`` into ``store`` (see the module doc), each entry with its
    input digest from ``digests`` (by entry name, ``key(unit)``). The caller closes the store."""
    digests = digests or {}
    conf = conf or ExecutorConfig()
    units = list(units)
    stats = RunStats()
    t0 = time.perf_counter()
    if not units:
        return stats
    if conf.kind == "local":
        with tqdm(total=len(units), desc=desc, unit=unit) as bar:
            for name, entry in work(units):
                store.write(name, entry, digests.get(name))
                bar.update()
                stats.units += 1
        stats.peak_rss_mb[str(os.getpid())] = peak_rss_mb()
    else:
        distributed = _import_distributed()
        client = get_client(conf)
        futures = _map_chunks(client, _run_chunk, work, units, conf,
                              lambda chunk: {key(u): digests[key(u)] for u in chunk if key(u) in digests},
                              parts_dir=str(store.parts_dir))
        try:
            with tqdm(total=len(units), desc=f"{desc} (dask)", unit=unit) as bar:
                for fut in distributed.as_completed(futures, loop=client.loop):
                    res = fut.result()
                    store.add_done(res["names"])
                    stats.units += len(res["names"])
                    pid = str(res["pid"])
                    stats.peak_rss_mb[pid] = max(stats.peak_rss_mb.get(pid, 0.0), res["peak_rss_mb"])
                    bar.update(len(res["names"]))
        except distributed.KilledWorker as err:
            raise RuntimeError(f"{desc}: a task killed its Dask worker repeatedly ({err}); the finished units are "
                               f"kept in {store.parts_dir}, rerun to go on.") from None
        finally:
            client.cancel([f for f in futures if not f.done()])
    stats.seconds = time.perf_counter() - t0
    if store.shard is not None:
        i, n = store.shard
        logger.info("Shard %d/%d of %s: %d %ss in part files under %s; run without --shard to merge.",
                    i, n, store.path, stats.units, unit, store.parts_dir)
    return stats


def _map_chunks(client, task: Callable, work: Callable, units: list, conf: ExecutorConfig,
                chunk_digests: Callable[[list], Mapping[str, str]] | None = None, **kwargs) -> list:
    """Submit ``task(work, chunk, threads=..., **kwargs)`` for every ``conf.chunk_size`` units
    (with ``chunk_digests``: also each chunk's input digests, ``chunk_digests(chunk)``, third)."""
    size = int(conf.chunk_size)
    chunks = [units[i:i + size] for i in range(0, len(units), size)]
    extra = [[chunk_digests(c) for c in chunks]] if chunk_digests is not None else []
    return client.map(task, [work] * len(chunks), chunks, *extra, threads=int(conf.threads_per_worker), pure=False,
                      **kwargs)


def _run_chunk_results(work, units: list, threads: int) -> dict:
    """A Dask task of :func:`imap`: compute ``units``; their (small) results go back to the client."""
    import torch

    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    return {"results": list(work(units)), "pid": os.getpid(), "peak_rss_mb": peak_rss_mb()}


def imap(work: Callable[[list], Iterable[tuple[str, Any]]], units: Sequence, conf: ExecutorConfig | None = None,
         desc: str = "units", unit: str = "unit", stats: RunStats | None = None) -> Iterator[tuple[str, Any]]:
    """``(name, result)`` of every unit, in completion order, for stages whose results are small
    (e.g. a query's log entry) and are recorded by the caller (a journal), not in part files."""
    conf = conf or ExecutorConfig()
    units = list(units)
    stats = stats if stats is not None else RunStats()
    if not units:
        return
    t0 = time.perf_counter()
    if conf.kind == "local":
        for name, res in tqdm(work(units), total=len(units), desc=desc, unit=unit):
            stats.units += 1
            yield name, res
        stats.peak_rss_mb[str(os.getpid())] = peak_rss_mb()
    else:
        distributed = _import_distributed()
        client = get_client(conf)
        futures = _map_chunks(client, _run_chunk_results, work, units, conf)
        try:
            with tqdm(total=len(units), desc=f"{desc} (dask)", unit=unit) as bar:
                for fut in distributed.as_completed(futures, loop=client.loop):
                    res = fut.result()
                    pid = str(res["pid"])
                    stats.peak_rss_mb[pid] = max(stats.peak_rss_mb.get(pid, 0.0), res["peak_rss_mb"])
                    for name, value in res["results"]:
                        stats.units += 1
                        bar.update()
                        yield name, value
        except distributed.KilledWorker as err:
            raise RuntimeError(f"{desc}: a task killed its Dask worker repeatedly ({err}); rerun to go on.") from None
        finally:
            client.cancel([f for f in futures if not f.done()])
    stats.seconds = time.perf_counter() - t0


def plan(units: Sequence, store: H5Store, conf: ExecutorConfig, key: Callable[[Any], str] = unit_key,
         done: Callable[[Any], bool] | None = None, digests: Mapping[str, str] | None = None,
         what: str = "entries") -> list:
    """The units this run computes: not yet in ``store`` (or ``done``), within this run's shard.

    ``digests``: ``{unit key: digest of its inputs}`` (:func:`gluestick_loc.provenance.unit_digest`);
    a unit stored with another digest is computed again, and the log names it. A shard refuses
    to join an output whose units were made from other inputs (it cannot redo the other shards')."""
    from .provenance import stale_units, units_recorded
    from .utils.h5 import list_parts

    done = done or (lambda u: key(u) in store)
    stale: set[str] = set()
    full = {key(u): digests[key(u)] for u in units} if digests is not None else {}
    if digests is not None and not (units_recorded(store.path, full) and not list_parts(store.parts_dir)):
        stored = store.stored_digests()
        mine = {key(u): digests[key(u)] for u in select_shard(units, conf.shard_spec, key)}
        stale = set(stale_units(mine, stored, store.path, what))
        if stale and conf.shard_spec is not None:
            raise ValueError(f"Shard {conf.shard} refused: {len(stale)} {what} of {store.path} were made from other "
                             f"inputs than this run's (e.g. {sorted(stale)[:3]}): the inputs changed since the run "
                             "it joins started. Run once without --shard, or delete the output and its parts.")
    return select_shard([u for u in units if key(u) in stale or not done(u)], conf.shard_spec, key)
