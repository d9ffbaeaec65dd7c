"""A split's episodes as a stream, shard by shard, so that generating a dataset holds one shard's
episodes and worlds at a time whatever ``--episodes`` is.

The stream interleaves the episode mix's scenario generators round-robin (every shard holds every
kind) and numbers the episodes 0..n-1 in that order. It is a pure function of (mix, domain, n, seed,
config): resuming replays it from the start, skipping the rows of finished shards, and checks that
the replayed episodes are the ones those shards were made from.

Each shard's episodes go to ``DIR/shards/episodes-00003.json.gz`` before the shard is built;
:func:`merge_episode_files` joins them into ``DIR/episodes.json.gz`` once the dataset is complete.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Iterator

from aqf.data.configuration_data import EpisodeMixConfig
from aqf.sim.configuration_sim import SimConfig
from aqf.sim.episodes import ObjectNavEpisode, load_episodes, save_episodes
from aqf.sim.scenarios import GenerationStats, episode_file_meta, goals_by_category, iter_episodes


class EpisodeStream:
    """Iterates ``list[ObjectNavEpisode]`` chunks of ``per_shard`` episodes with their
    ``goals_by_category`` block; :attr:`stats` sums the generators' statistics so far, each rejection
    reason prefixed by its scenario."""

    def __init__(self, mix: EpisodeMixConfig, domain: str, n: int, seed: int, sim: SimConfig, per_shard: int):
        self.domain, self.n, self.seed, self.sim, self.per_shard = domain, int(n), int(seed), sim, int(per_shard)
        self.counts = {k: c for k, c in mix.counts(self.n).items() if c > 0}
        self.any_category = mix.any_category
        self._stats = {k: GenerationStats() for k in self.counts}

    @property
    def stats(self) -> GenerationStats:
        total = GenerationStats()
        for scenario, st in self._stats.items():
            total.scenes += st.scenes
            total.candidates += st.candidates
            total.rejected += st.rejected
            total.unreachable += st.unreachable
            for reason, k in st.reasons.items():
                total.reasons[f"{scenario}: {reason}"] = total.reasons.get(f"{scenario}: {reason}", 0) + k
        return total

    def file_meta(self) -> dict:
        """The ``aqf`` block of the split's episode file (so its scenes regenerate)."""
        return episode_file_meta(self.sim, self.seed, self.stats)

    def _episodes(self) -> Iterator[tuple[ObjectNavEpisode, dict[str, list[dict]]]]:
        gens = [
            iter_episodes(
                scenario, self.domain, count, self.seed, self.sim, self._stats[scenario], any_category=self.any_category
            )
            for scenario, count in self.counts.items()
        ]
        number = 0
        while gens:
            alive = []
            for gen in gens:
                got = next(gen, None)
                if got is None:
                    continue
                ep, world = got
                ep = dataclasses.replace(ep, episode_id=f"{ep.scenario}-{self.domain}-{number:05d}")
                number += 1
                # goal entries are read now: the generator may close this world on its next step
                yield ep, goals_by_category([ep], {ep.scene_id: world})
                alive.append(gen)
            gens = alive

    def __iter__(self) -> Iterator[tuple[list[ObjectNavEpisode], dict[str, list[dict]]]]:
        chunk: list[ObjectNavEpisode] = []
        goals: dict[str, list[dict]] = {}
        for ep, g in self._episodes():
            chunk.append(ep)
            for key, entries in g.items():
                goals.setdefault(key, entries)
            if len(chunk) == self.per_shard:
                yield chunk, goals
                chunk, goals = [], {}
        if chunk:
            yield chunk, goals


def shard_episode_file(root: Path, index: int) -> Path:
    return Path(root) / "shards" / f"episodes-{index:05d}.json.gz"


def save_shard_episodes(root: Path, index: int, episodes: list[ObjectNavEpisode], goals: dict) -> None:
    path = shard_episode_file(root, index)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_episodes(path, episodes, goals)


def merge_episode_files(root: Path, n_shards: int, meta: dict) -> Path:
    """Writes ``DIR/episodes.json.gz`` (atomically) from the shards' episode files, in shard order."""
    episodes: list[ObjectNavEpisode] = []
    goals: dict[str, list[dict]] = {}
    for i in range(n_shards):
        part = load_episodes(shard_episode_file(root, i))
        episodes.extend(part.episodes)
        for key, entries in part.goals_by_category.items():
            goals.setdefault(key, entries)
    return save_episodes(Path(root) / "episodes.json.gz", episodes, goals, meta)
