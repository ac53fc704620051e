"""One policy's closed-loop scores over several world seeds: each seed's routes are one sample (its
`drive_results.Summary`), and the table gives the mean ± sd over seeds (ddof 1; 0 with one seed) with
the seeds and route counts beside it, as issue 25 asks ("seeds and route counts in the table").
NeuroNCAP is averaged over the seeds that had stationary-obstacle routes, and says how many routes."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from occvla.drive.drive_results import Summary


@dataclass(frozen=True)
class MeanSd:
    mean: float
    sd: float
    n: int  # seeds it is over

    @classmethod
    def of(cls, values: list[float]) -> MeanSd | None:
        if not values:
            return None
        return cls(float(np.mean(values)), float(np.std(values, ddof=1)) if len(values) > 1 else 0.0, len(values))

    def text(self, digits: int = 1) -> str:
        return f"{self.mean:.{digits}f} ± {self.sd:.{digits}f}"


@dataclass(frozen=True)
class SeedsSummary:
    policy: str
    seeds: tuple[int, ...]
    routes: int  # over all seeds
    driving_score: MeanSd
    route_completion_pct: MeanSd
    success_rate_pct: MeanSd
    neuroncap: MeanSd | None
    neuroncap_routes: int
    infractions: dict[str, int]  # summed over seeds
    per_seed_driving_score: dict[int, float]
    policy_s_per_step: float  # route-step weighted over seeds
    render_s_per_step: float
    sim_s_per_step: float

    def to_json(self) -> dict:
        return asdict(self)


def summarise_seeds(policy: str, by_seed: dict[int, Summary]) -> SeedsSummary:
    """`by_seed`: each world seed's summary of this policy's routes."""
    if not by_seed:
        raise ValueError(f"{policy}: no seeds to summarise")
    seeds = tuple(sorted(by_seed))
    parts = [by_seed[s] for s in seeds]
    infractions: dict[str, int] = {}
    for p in parts:
        for kind, count in p.infractions.items():
            infractions[kind] = infractions.get(kind, 0) + count
    steps = sum(p.steps for p in parts)

    def per_step(key: str) -> float:
        return sum(getattr(p, key) * p.steps for p in parts) / max(steps, 1)

    return SeedsSummary(
        policy=policy, seeds=seeds, routes=sum(p.routes for p in parts),
        driving_score=MeanSd.of([p.driving_score for p in parts]),
        route_completion_pct=MeanSd.of([p.route_completion_pct for p in parts]),
        success_rate_pct=MeanSd.of([p.success_rate_pct for p in parts]),
        neuroncap=MeanSd.of([p.neuroncap for p in parts if p.neuroncap is not None]),
        neuroncap_routes=sum(p.neuroncap_routes for p in parts), infractions=infractions,
        per_seed_driving_score={s: by_seed[s].driving_score for s in seeds},
        policy_s_per_step=per_step("policy_s_per_step"), render_s_per_step=per_step("render_s_per_step"),
        sim_s_per_step=per_step("sim_s_per_step"),
    )


SEEDS_TABLE_HEADER = ("| policy | seeds | routes | DS (mean ± sd over seeds) | DS per seed | RC (%) | success (%) "
                      "| NeuroNCAP (routes) | infractions | render s/step | policy s/step | sim s/step |\n"
                      "| --- | --- | ---: | ---: | --- | ---: | ---: | ---: | --- | ---: | ---: | ---: |")


def seeds_row(s: SeedsSummary) -> str:
    per_seed = ", ".join(f"{seed}: {ds:.1f}" for seed, ds in s.per_seed_driving_score.items())
    ncap = "-" if s.neuroncap is None else f"{s.neuroncap.text(2)} ({s.neuroncap_routes})"
    infractions = ", ".join(f"{k} {v}" for k, v in sorted(s.infractions.items())) or "none"
    return (f"| {s.policy} | {', '.join(map(str, s.seeds))} | {s.routes} | {s.driving_score.text()} | {per_seed} "
            f"| {s.route_completion_pct.text()} | {s.success_rate_pct.text(0)} | {ncap} | {infractions} "
            f"| {s.render_s_per_step:.3f} | {s.policy_s_per_step:.3f} | {s.sim_s_per_step:.3f} |")
