"""Acceptance / rejection rates of the multi-object scene step on UMD_i composites.

For each skill part (``grasp``, ``contain``) and each UMD_i object ``d`` of a class without
that affordance (so every one of the 16 classes is a distractor at least once: bowl, cup
and pot for ``grasp``, the 12 others for ``contain``), one composite is made
(:func:`affcorrs.skills.composite.compose`): two true objects of two classes that have the
affordance, and ``d``, in a seeded random order; the support is an object of a third class
with the affordance (inter-class, as in the paper's robot scenes), its ground-truth part the
query.  Every choice is seeded; no constant is fitted here.

Counted per object (instances are matched to the dataset objects by overlap > 0.5): a true
object is a hit when accepted, a distractor a correct rejection when rejected; a composite
succeeds (the paper's criterion) when every true object is accepted and no distractor is.
Both decisions are reported: ``appearance`` (the default, geometry term off for the decision)
and ``scores`` (the full model's scores), from the same runs.

    python bench/skills_composites.py --out runs/skills_composites.json
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

SKILL_PARTS = ("grasp", "contain")


def plan(samples, seed: int = 0) -> list[dict]:
    from affcorrs.datasets.umdi import affordance_presence

    pres = affordance_presence(samples)
    by_cls: dict[str, list] = defaultdict(list)
    for s in samples:
        by_cls[s.cls].append(s)
    rng = np.random.default_rng(seed)
    jobs = []
    for aff in SKILL_PARTS:
        pos_cls = sorted({s.cls for s in samples if aff in pres[s.name]})
        for d in sorted((s for s in samples if aff not in pres[s.name]), key=lambda s: s.name):
            cls3 = rng.choice(pos_cls, size=3, replace=False)
            sup_c, a_c, b_c = (str(c) for c in cls3)
            pick = lambda c: by_cls[c][int(rng.integers(len(by_cls[c])))]  # noqa: E731
            sup, a, b = pick(sup_c), pick(a_c), pick(b_c)
            while aff not in pres[sup.name] or aff not in pres[a.name] or aff not in pres[b.name]:
                sup, a, b = pick(sup_c), pick(a_c), pick(b_c)
            objs = [a, b, d]
            order = rng.permutation(3)
            jobs.append(
                {
                    "part": aff,
                    "support": sup.name,
                    "objects": [objs[i].name for i in order],
                    "true": [a.name, b.name],
                    "distractor": d.name,
                }
            )
    return jobs


def run(job: dict, model, s_by_name, cache: dict, memory=None, mem_args=None) -> dict:
    from affcorrs.inputs import load_depth
    from affcorrs.scenes import (
        OBJECT_RULES,
        SceneConfig,
        object_decision,
        prepare_scene_support,
        scene_transfer,
        transfer_scene,
    )
    from affcorrs.skills.composite import compose

    sc = SceneConfig() if mem_args is None else SceneConfig(shape_reference=mem_args["shape_reference"])

    aff = job["part"]
    c = compose([s_by_name[n] for n in job["objects"]])
    depth_m = load_depth(c.depth, None, name="composite depth", depth_scale=c.camera.depth_scale)
    t0 = time.perf_counter()
    if memory is None:
        key = (job["support"], aff)
        if key not in cache:
            S = s_by_name[job["support"]]
            cache[key] = prepare_scene_support(model, S.load_rgb(), {aff: S.gt(aff)}, depth=S.load_depth())
        res = transfer_scene(model, cache[key], c.rgb, depth_m, c.camera)
    else:
        # the memory of the other classes: never a class of this composite's objects
        own = {s_by_name[n].cls for n in job["objects"]}
        full, dec = memory
        mem = full.derived(keep=lambda name, cls: cls not in own)
        dmem = None if dec is None else dec.derived(keep=lambda name, cls: cls not in own)
        ot = scene_transfer(mem, [aff], mem_args["settings"], dmem)
        res = transfer_scene(model, None, c.rgb, depth_m, c.camera, config=sc, object_transfer=ot, parts=[aff])
    secs = time.perf_counter() - t0
    rows = []
    used = set()
    for i, name in enumerate(c.names):
        m = c.masks[i]
        best, ov = None, 0.0
        for o in res.objects:
            f = float((o.instance.mask & m).sum() / max(1, m.sum()))
            if f > ov:
                best, ov = o, f
        found = best is not None and ov > 0.5 and best.instance.id not in used
        if found:
            used.add(best.instance.id)
        p = best.parts.get(aff) if found else None
        acc_app = bool(found and p is not None and p.accepted)
        acc_sc = bool(found and p is not None and p.full_best_score > p.background_energy and p.full_pixels > 0)
        # the other object-level rules, from the same quantities (scenes.object_decision, one path)
        acc_lm = bool(found and p is not None and p.likely_match)
        acc_sb = bool(
            found
            and p is not None
            and object_decision(
                "shape+buddies",
                (p.likely_match, None),
                p.shape_ratio,
                p.buddy_share,
                sc.shape_tolerance,
                sc.min_buddy_share,
            )[0]
        )
        by_rule = {
            f"accepted_rule_{rule}": bool(
                found
                and p is not None
                and object_decision(
                    rule,
                    (bool(p.likely_match), None),
                    p.shape_ratio,
                    p.buddy_share,
                    sc.shape_tolerance,
                    sc.min_buddy_share,
                    p.memory_share,
                    sc.min_memory_share,
                    p.concavity,
                    sc.min_concavity,
                )[0]
            )
            for rule in OBJECT_RULES
        }
        rows.append(
            {
                **by_rule,
                "object": name,
                "true": name in job["true"],
                "found": found,
                "overlap": ov,
                "accepted_appearance": acc_app,
                "accepted_scores": acc_sc,
                "accepted_likely_match": acc_lm,
                "accepted_shape_buddies": acc_sb,
                "likely_match": None if p is None else p.likely_match,
                "shape_ratio": None if p is None else p.shape_ratio,
                "buddy_share": None if p is None else p.buddy_share,
                "memory_share": None if p is None else p.memory_share,
                "concavity": None if p is None else p.concavity,
                "supports": None if p is None else p.supports,
                "best_score_appearance": None if p is None else p.best_score,
                "best_score_full": None if p is None else p.full_best_score,
                "background_energy": None if p is None else p.background_energy,
                "skill_ok": bool(p is not None and p.skill_output is not None),
                "order": best.order if found else None,
            }
        )
    extra = [o.instance.id for o in res.objects if o.instance.id not in used]
    return {
        **job,
        "objects_result": rows,
        "extra_instances": len(extra),
        "extra_accepted": sum(1 for o in res.objects if o.instance.id not in used and o.accepted),
        "seconds": secs,
    }


#: decisions reported: appearance = the default object rule (SceneConfig(): likely match on the
#: appearance scores, then the shape test), scores = the likely-match rule on the full model's
#: scores, likely_match = the likely-match rule alone (appearance), shape_buddies = the default
#: plus the joint best-buddy share
MODES = ("appearance", "scores", "likely_match", "shape_buddies")


#: the memory vote's thresholds tried (vote shares of 5 neighbours are multiples of 0.2)
MEMORY_THRESHOLDS = (0.2, 0.4, 0.6, 0.8, 1.0)


def _success_at(r: dict, rule: str, threshold: float) -> bool:
    from affcorrs.scenes import SceneConfig, object_decision

    sc = SceneConfig()

    def acc(o: dict) -> bool:
        return bool(
            o["found"]
            and o.get("likely_match")
            and object_decision(
                rule,
                (True, None),
                o["shape_ratio"],
                o["buddy_share"],
                sc.shape_tolerance,
                sc.min_buddy_share,
                o["memory_share"],
                threshold,
                o["concavity"],
                sc.min_concavity,
            )[0]
        )

    objs = r["objects_result"]
    return all(acc(o) for o in objs if o["true"]) and not any(acc(o) for o in objs if not o["true"])


def memory_threshold_held_out(results: list[dict]) -> dict:
    """Scene success of the memory rules with the vote's threshold chosen held out: each composite
    gets the threshold with the best success on the composites sharing none of its classes."""
    out = {}
    cls = [{n.rsplit("_", 1)[0] for n in r["objects"]} for r in results]
    for rule in ("memory", "shape+memory"):
        table = {t: [_success_at(r, rule, t) for r in results] for t in MEMORY_THRESHOLDS}
        chosen, succ = [], []
        for i in range(len(results)):
            rest = [j for j in range(len(results)) if not (cls[j] & cls[i])]
            best = max(MEMORY_THRESHOLDS, key=lambda t: (np.mean([table[t][j] for j in rest]) if rest else 0.0, -t))
            chosen.append(best)
            succ.append(table[best][i])
        out[rule] = {
            "scene_success_held_out": float(np.mean(succ)) if succ else None,
            "thresholds_chosen": {str(t): chosen.count(t) for t in MEMORY_THRESHOLDS if chosen.count(t)},
            "scene_success_by_threshold_in_sample": {str(t): float(np.mean(v)) for t, v in table.items()},
        }
    return out


def summarise(results: list[dict]) -> dict:
    out = {}
    keys = results[0]["objects_result"][0].keys() if results and results[0]["objects_result"] else ()
    rule_modes = [k.removeprefix("accepted_") for k in keys if k.startswith("accepted_rule_")]
    for mode in (*MODES, *rule_modes):
        k = f"accepted_{mode}"
        per = {}
        for aff in (*SKILL_PARTS, "all"):
            rs = [r for r in results if aff == "all" or r["part"] == aff]
            tr = [o for r in rs for o in r["objects_result"] if o["true"]]
            ds = [o for r in rs for o in r["objects_result"] if not o["true"]]
            succ = [
                all(o[k] for o in r["objects_result"] if o["true"])
                and not any(o[k] for o in r["objects_result"] if not o["true"])
                for r in rs
            ]
            per[aff] = {
                "composites": len(rs),
                "true_objects": len(tr),
                "distractors": len(ds),
                "true_accepted": float(np.mean([o[k] for o in tr])) if tr else None,
                "distractors_rejected": float(np.mean([not o[k] for o in ds])) if ds else None,
                "scene_success": float(np.mean(succ)) if succ else None,
            }
        dist_cls = defaultdict(list)
        for r in results:
            for o in r["objects_result"]:
                if not o["true"]:
                    dist_cls[o["object"].rsplit("_", 1)[0]].append(not o[k])
        per["distractor_rejected_by_class"] = {c: float(np.mean(v)) for c, v in sorted(dist_cls.items())}
        out[mode] = per
    if "memory_share" in keys:
        out["memory_threshold_held_out"] = memory_threshold_held_out(results)
    out["instances_found"] = float(np.mean([o["found"] for r in results for o in r["objects_result"]]))
    out["extra_instances"] = int(sum(r["extra_instances"] for r in results))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=None, help="UMD_i root (default: affcorrs.datasets.umdi.default_data_root())")
    ap.add_argument("--backbone", default="vgg16_hed")
    ap.add_argument("--limit", type=int, default=0, help="only the first N composites (0 = all)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--shard", default="0/1", metavar="I/N", help="run only composites i, i+N, ... (merge with --merge)"
    )
    ap.add_argument("--merge", nargs="*", metavar="JSON", help="merge shard outputs instead of running")
    ap.add_argument("--out", required=True, help="JSON output file")
    ap.add_argument(
        "--memory",
        action="store_true",
        help="each object's supports retrieved from a memory of every UMD_i object of the other classes "
        "(affcorrs.memory; objects without the part vote as negatives) instead of the one planned support",
    )
    from affcorrs.cli.args import add_memory_args, memory_settings
    from affcorrs.memory import MemorySettings

    add_memory_args(ap, defaults=MemorySettings.scene(), scene=True)  # the scene step's defaults
    ap.add_argument(
        "--shape-reference",
        default="fused",
        choices=("first", "fused"),
        help="memory mode: SceneConfig.shape_reference, whose elongation the shape test compares with (default fused)",
    )
    ap.add_argument(
        "--memory-library",
        default=None,
        help="library folder of the memory (default: a temporary folder, filled with every UMD_i object)",
    )
    ap.add_argument("--cache", default=None, help="feature cache folder shared across runs (default: none)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    from affcorrs import AffCorrs
    from affcorrs.datasets.umdi import load_dataset

    if args.merge:
        shards = [json.loads(Path(f).read_text()) for f in args.merge]
        results = [r for sh in shards for r in sh["composites"]]
        extra = {
            "memory": shards[0].get("memory"),
            "precision": shards[0].get("precision"),
            "shards": [sh.get("command") for sh in shards],
        }
        return report(args, results, sum(sh["seconds"] for sh in shards), extra)
    samples = load_dataset(args.data)
    s_by_name = {s.name: s for s in samples}
    jobs = plan(samples, args.seed)
    if args.limit:
        jobs = jobs[: args.limit]
    i_shard, n_shard = (int(v) for v in args.shard.split("/"))
    jobs = jobs[i_shard::n_shard]
    model = AffCorrs.from_pretrained(args.backbone)
    cache: dict = {}
    results = []
    memory = build_memory(args, model, samples) if args.memory else None
    mem_args = {"settings": memory_settings(args, MemorySettings.scene()), "shape_reference": args.shape_reference}
    t0 = time.perf_counter()
    for i, job in enumerate(jobs):
        r = run(job, model, s_by_name, cache, memory, mem_args)
        results.append(r)
        flags = " ".join(
            f"{o['object']}{'*' if o['true'] else ''}:{'A' if o['accepted_appearance'] else 'r'}"
            for o in r["objects_result"]
        )
        print(f"[{i + 1}/{len(jobs)}] {job['part']} from {job['support']}: {flags} ({r['seconds']:.1f} s)", flush=True)
    return report(args, results, time.perf_counter() - t0, {"precision": model.provenance()["precision"]})


def build_memory(args, model, samples):
    """(full-model Memory, decision-model Memory or None) over a library holding every UMD_i
    object with its ground-truth parts (written once into ``--memory-library``)."""
    import tempfile

    from affcorrs.cli.args import memory_settings
    from affcorrs.eval.runner import ground_truths
    from affcorrs.inputs import depth_units
    from affcorrs.library import Library
    from affcorrs.memory import Memory, MemorySettings
    from affcorrs.scenes import decision_model

    root = Path(args.memory_library) if args.memory_library else Path(tempfile.mkdtemp(prefix="affcorrs-memory-"))
    lib = Library(root)
    have = set(lib.names())
    for s in samples:
        if s.name not in have:
            lib.add(
                s.name, s.load_rgb(), ground_truths(s, s.load_labels()), cls=s.cls, depth=depth_units(s.load_depth())
            )
    t0 = time.perf_counter()
    settings = memory_settings(args, MemorySettings.scene())
    mem = Memory(lib, model, settings, max_supports=512, cache_dir=Path(args.cache) if args.cache else None)
    print(f"memory of {len(mem)} views in {time.perf_counter() - t0:.0f} s ({root})", flush=True)
    dm = decision_model(model)
    return mem, (None if dm is model else mem.derived(dm))


def report(args, results: list[dict], seconds: float, extra: dict | None = None) -> int:
    from affcorrs.cli.args import memory_settings
    from affcorrs.memory import MemorySettings
    from affcorrs.outputs import save_json

    summary = summarise(results)
    save_json(
        args.out,
        {
            "command": " ".join(sys.argv),
            "backbone": args.backbone,
            "seed": args.seed,
            "memory": (
                {**memory_settings(args, MemorySettings.scene()).to_dict(), "shape_reference": args.shape_reference}
                if getattr(args, "memory", False)
                else None
            ),
            **(extra or {}),
            "seconds": seconds,
            "summary": summary,
            "composites": results,
        },
    )
    fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    for mode in [m for m in summary if isinstance(summary[m], dict) and "all" in summary[m]]:
        for aff in (*SKILL_PARTS, "all"):
            v = summary[mode][aff]
            print(
                f"{mode:10s} {aff:8s} composites {v['composites']:3d}: true accepted {fmt(v['true_accepted'])} "
                f"({v['true_objects']}), distractors rejected {fmt(v['distractors_rejected'])} "
                f"({v['distractors']}), scene success {fmt(v['scene_success'])}"
            )
        print(
            f"{mode:10s} distractors rejected by class: "
            + ", ".join(f"{c} {r:.2f}" for c, r in summary[mode]["distractor_rejected_by_class"].items())
        )
    print(f"instances found {summary['instances_found']:.3f}, extra instances {summary['extra_instances']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
