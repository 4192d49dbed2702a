"""Numbers quoted in experiments/discussion.md, filled in from summary.json each time RESULTS.md is
drawn, so the hand-written discussion cannot go stale as seeds and runs come in.

A quote is `{{...}}` with fields separated by `|` (spaces around them are ignored):

    {{care - car | test-hard | r_cls}}                 paired difference, x100: +4.0 [-2.2, +10.0]
    {{care - plantf | test-hard | r_cls | comfortable}}  the same on a Table 2 sub-metric
    {{care | test-random | nr_cls}}                    one arm's mean, x100: 63.6 [58.7, 68.6]
    {{factor risk | test-hard | r_cls}}                2 x 2 effect: factor risk, mdca or interaction
    {{care - car | test-hard | r_cls | plan_var_mean}} tail risk (plan_* keys): raw, 3 digits
    {{verdict | CARE best overall}}                    a claim's verdict (experiments/study_stats.py)
    {{seeds | care}}                                   how many seeds of an arm were evaluated
    {{val-corr attention | test-random | r_cls}}       final validation minADE against a closed-loop
                                                       score over one ego-encoder family's runs:
                                                       r = -0.94 (Spearman -0.82, permutation p = 0.004, 10 runs)
    {{seed-range care-nll | test-hard | r_cls}}        an arm's own score against the 95% prediction
                                                       interval of one more CARE seed: 43.1, inside
                                                       CARE's one-seed range [22.4, 68.5] (4 seeds)
    {{val-fit care-s4 | attention | test-hard | r_cls}} one run's score against the line of score on
                                                       final validation minADE over the other runs of
                                                       its family: 44.6 ± 5.6 (fit over the other 12
                                                       attention runs); scored 31.7, 12.9 below,
                                                       outside the band

An arm is a variant (base, base_risk, plantf, car, care), an ablation (care-nll, ...), a
risk-aware choice (care+risksel) or a reference (ref:constant_velocity); a split is its summary key
or one of the short names `fresh`, `waymo`, `nuscenes`. A quote whose arms have no data yet reads
"(not run yet)"; a quote that names an unknown arm, split, mode, metric or claim is an error that
names the quote and what was expected, so a typo never reaches RESULTS.md.
"""

from __future__ import annotations

import re

from care_jax.metrics.registry import TABLE2
from experiments import study as study_lib
from experiments import study_stats
from experiments.study_tables import fmt, fmt_corr, fmt_seed_range, fmt_val_fit, val_correlation, val_fit_left_out

QUOTE = re.compile(r"\{\{(.*?)\}\}", re.S)
NOT_RUN = "(not run yet)"
FACTOR_NAMES = {"risk": 0, "mdca": 1, "interaction": 2}  # study_stats.FACTORS, in order
METRICS = ("score",) + tuple(k for _, k in TABLE2)
TAIL_METRICS = ("plan_var_mean", "plan_cvar_mean", "plan_cvar_max")
REAL_ALIASES = {"waymo": "womd_scenarionet", "nuscenes": "nuscenes_scenarionet"}
FAMILIES = {k: vs for k, _, vs in study_lib.ENCODER_FAMILIES}  # ego-encoder family -> its variants


class QuoteError(ValueError):
    pass


def known_arms(summary: dict) -> set[str]:
    """Every arm the study defines (whether run yet or not) and every arm the summary holds."""
    study = study_lib.Study()
    arms = {e.arm for e in study_lib.evals(study) if e.arm} | {f"ref:{p}" for p in study_lib.REFERENCE_PLANNERS}
    for section in ("evals", "tail_risk"):
        arms |= {e.get("arm") for e in summary.get(section, {}).values() if e.get("arm")}
    return arms


def split_key(summary: dict, name: str) -> str:
    splits = list(summary.get("study", {}).get("splits", []))
    if name in splits:
        return name
    if name == "fresh":
        fresh = [s for s in splits if s.startswith("synthetic:")]
        if fresh:
            return fresh[0]
    if name in REAL_ALIASES and REAL_ALIASES[name] in splits:
        return REAL_ALIASES[name]
    raise QuoteError(f"unknown split {name!r}; expected one of {splits + ['fresh'] + sorted(REAL_ALIASES)}")


def parse_contrast(summary: dict, text: str) -> tuple[dict, bool]:
    """(weights, signed) of `a - b`, `a` or `factor <name>`."""
    if text.startswith("factor "):
        name = text[len("factor "):].strip()
        if name not in FACTOR_NAMES:
            raise QuoteError(f"unknown factor {name!r}; expected one of {sorted(FACTOR_NAMES)}")
        return study_stats.FACTORS[FACTOR_NAMES[name]][1], True
    arms = [a.strip() for a in text.split(" - ")]
    if len(arms) > 2 or not all(arms):
        raise QuoteError(f"expected 'a - b', 'a' or 'factor <name>', not {text!r}")
    known = known_arms(summary)
    for a in arms:
        if a not in known:
            raise QuoteError(f"unknown arm {a!r}; expected one of {sorted(known)}")
    if len(arms) == 1:
        return {arms[0]: 1.0}, False
    return study_stats.difference(*arms), True


def check_closed_loop_mode(mode: str) -> None:
    if mode not in study_lib.CLOSED_LOOP:
        raise QuoteError(f"unknown mode {mode!r}; expected one of {list(study_lib.CLOSED_LOOP)}")


def claim_verdicts(summary: dict) -> dict:
    return {c["name"]: c["verdict"] for c in study_stats.evaluate_claims(summary)}


def quote(summary: dict, body: str, verdicts: dict | None = None) -> str:
    """The text of one quote (the part between the braces); `verdicts` (claim_verdicts), when
    given, saves evaluating every claim again for each verdict quote."""
    fields = [f.strip() for f in body.split("|")]
    if fields[0] == "verdict":
        claims = claim_verdicts(summary) if verdicts is None else verdicts
        if len(fields) != 2 or fields[1] not in claims:
            raise QuoteError(f"expected {{{{verdict | <claim>}}}} with a claim of {sorted(claims)}")
        return claims[fields[1]]
    if fields[0] == "seeds":
        if len(fields) != 2:
            raise QuoteError("expected {{seeds | <arm>}}")
        weights, signed = parse_contrast(summary, fields[1])
        if signed:
            raise QuoteError("expected one arm in {{seeds | <arm>}}")
        (arm,) = weights
        return str(len([s for s in study_stats.arm_entries(summary.get("evals", {}), arm) if s is not None]))
    if fields[0].startswith("val-corr"):
        family = fields[0][len("val-corr"):].strip()
        if len(fields) != 3 or family not in FAMILIES:
            raise QuoteError(
                f"expected {{{{val-corr <family> | <split> | <mode>}}}} with a family of {sorted(FAMILIES)}"
            )
        check_closed_loop_mode(fields[2])
        return fmt_corr(val_correlation(summary, FAMILIES[family], split_key(summary, fields[1]), fields[2]))
    if fields[0].startswith("val-fit"):
        run = fields[0][len("val-fit"):].strip()
        if len(fields) != 4 or fields[1] not in FAMILIES:
            raise QuoteError(
                f"expected {{{{val-fit <run> | <family> | <split> | <mode>}}}} with a family of {sorted(FAMILIES)}"
            )
        check_closed_loop_mode(fields[3])
        runs = {n for n, t in summary.get("training", {}).items()
                if t.get("group") == "main" and t.get("variant") in FAMILIES[fields[1]]}
        if run not in runs:
            raise QuoteError(f"unknown run {run!r} of the {fields[1]} family; expected one of {sorted(runs)}")
        res = val_fit_left_out(summary, FAMILIES[fields[1]], run, split_key(summary, fields[2]), fields[3])
        return fmt_val_fit(res, fields[1])
    if fields[0].startswith("seed-range"):
        if len(fields) != 3:
            raise QuoteError("expected {{seed-range <arm> | <split> | <mode>}}")
        weights, signed = parse_contrast(summary, fields[0][len("seed-range"):].strip())
        if signed:
            raise QuoteError("expected one arm in {{seed-range <arm> | <split> | <mode>}}")
        check_closed_loop_mode(fields[2])
        (arm,) = weights
        res = study_stats.against_seed_spread(
            summary.get("evals", {}), arm, "care", split_key(summary, fields[1]), fields[2]
        )
        return NOT_RUN if res is None else fmt_seed_range(res)
    if len(fields) not in (3, 4):
        raise QuoteError("expected {{<contrast> | <split> | <mode>}} or {{<contrast> | <split> | <mode> | <metric>}}")
    weights, signed = parse_contrast(summary, fields[0])
    split = split_key(summary, fields[1])
    if fields[2] not in study_lib.MODES:
        raise QuoteError(f"unknown mode {fields[2]!r}; expected one of {list(study_lib.MODES)}")
    key = fields[3] if len(fields) == 4 else "score"
    if key not in METRICS + TAIL_METRICS:
        raise QuoteError(f"unknown metric {key!r}; expected one of {list(METRICS + TAIL_METRICS)}")
    tail = key in TAIL_METRICS
    res = study_stats.contrast(summary.get("tail_risk" if tail else "evals", {}), weights, split, fields[2], key)
    if res is None:
        return NOT_RUN
    return fmt(res, scale=1.0 if tail else 100.0, digits=3 if tail else 1, signed=signed)


def fill(text: str, summary: dict, where: str = "experiments/discussion.md") -> str:
    """`text` with every quote replaced by its value; QuoteError names `where`, the line and the quote."""
    verdicts = claim_verdicts(summary) if re.search(r"\{\{\s*verdict\s*\|", text) else None

    def one(m: re.Match) -> str:
        try:
            return quote(summary, m.group(1).strip(), verdicts)
        except QuoteError as e:
            line = text.count("\n", 0, m.start()) + 1
            raise QuoteError(f"{where}:{line}: {m.group(0)}: {e}") from None

    return QUOTE.sub(one, text)
