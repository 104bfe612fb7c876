"""Episodes of many conditions against one server, on a few worker threads.

Each worker owns an environment and a ``T2MemClient``; the server batches the workers' requests.
A job is (condition, environment seed, evaluation seed); the sampling seed of an episode is
``noise_seed(seed, k)``, the same for every condition (the paper keeps the diffusion seed fixed
across conditions).
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from t2mem_client.sdk import T2MemClient
from t2mem_evaluation.conditions import Outcome, run_condition


@dataclass(frozen=True)
class Job:
    condition: str
    seed: int
    sample_seed: int
    donor: int | None = None


def noise_seed(seed: int, sample_seed: int) -> int:
    return 1_000_003 * (sample_seed + 1) + seed


def run_jobs(
    jobs: Sequence[Job],
    address: str,
    make_env: Callable[[], object],
    *,
    difficulty: str = "easy",
    workers: int = 2,
    transport: str = "grpc",
    on_done: Callable[[Outcome], None] | None = None,
) -> list[Outcome]:
    """Run every job; returns the outcomes in job order. The first error stops the run and is raised."""
    todo: queue.Queue[tuple[int, Job]] = queue.Queue()
    for i, job in enumerate(jobs):
        todo.put((i, job))
    results: list[Outcome | None] = [None] * len(jobs)
    errors: list[BaseException] = []
    lock = threading.Lock()

    def work() -> None:
        env = make_env()
        try:
            with T2MemClient(address, transport) as client:
                while not errors:
                    try:
                        i, job = todo.get_nowait()
                    except queue.Empty:
                        return
                    out = run_condition(
                        job.condition,
                        env,
                        client,
                        job.seed,
                        job.sample_seed,
                        noise_seed(job.seed, job.sample_seed),
                        difficulty=difficulty,
                        donor=job.donor,
                    )
                    with lock:
                        results[i] = out
                        if on_done is not None:
                            on_done(out)
        except BaseException as err:  # surfaced in the caller's thread
            errors.append(err)
        finally:
            env.close()

    threads = [threading.Thread(target=work, daemon=True) for _ in range(max(1, workers))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        raise errors[0]
    return [r for r in results if r is not None]
