"""Merges the bench runs of 2026-12-18 into benches/sim/bench.{json,md} (see the note it writes)."""
import json, sys, subprocess
from pathlib import Path
sys.path.insert(0, '/work/main/scripts')
from followersim import bench
from followersim.range_study import fix_errors
from followersim.metrics import GOAL, PAPER
R = Path('/work/main')
# (out dir, {label: run folder}) in order of preference.
first = {'siamese:fitted': 'siamese', 'siamese': 'siamese_area', 'baseline:fitted': 'baseline', 'baseline': 'baseline_area',
         'ideal:fitted': 'ideal', 'ideal': 'ideal_area', 'floor': 'floor'}
later = {'siamese': 'siamese', 'siamese:fitted': 'siamese_fitted', 'baseline': 'baseline', 'baseline:fitted': 'baseline_fitted',
         'ideal': 'ideal', 'ideal:fitted': 'ideal_fitted', 'floor': 'floor'}
sources = [(R / 'out/bench_sim_new', first), (R / 'out/bench_sim_rest', later), (R / 'out/bench_sim_rest2', later),
           (R / 'out/bench_sim_rest3', later)]
old = json.loads(subprocess.run(['git', 'show', '696632e:benches/sim/bench.json'], cwd=R, capture_output=True, text=True).stdout)
old_floor = {r['scenario']: r for r in old['rows'] if r['model'] == 'floor'}
scenarios = [p.stem for p in sorted((R / 'scripts/scenarios').glob('*.toml'))]
labels = ['siamese', 'siamese:fitted', 'baseline', 'baseline:fitted', 'ideal', 'ideal:fitted']
rows, where = [], {}
for sc in scenarios:
    for lab in labels + ['floor']:
        for out, names in sources:
            p = out / sc / names[lab]
            if (p / 'results.json').is_file() and (p / 'truth.jsonl').is_file():
                doc = json.loads((p / 'results.json').read_text())
                ctl = doc['info'].get('controller')
                doc = {**doc, **(fix_errors(p) if ctl == 'binary' else {})}
                rows.append({'scenario': sc, 'model': lab, **{k: doc.get(k) for k, *_ in bench.COLUMNS},
                             'range_m': doc.get('range_m'), 'cmd_limit_ok': doc.get('cmd_limit_ok'),
                             'airframe': doc['info'].get('airframe'), 'background': doc['info'].get('background'),
                             'missed_frames': doc.get('missed_frames'), 'reacquire_failures': doc.get('reacquire_failures'),
                             'wall_s': doc['info'].get('wall_s'), 'run': str(p.relative_to(R))})
                where.setdefault(str(out.relative_to(R)), []).append(f'{sc}/{lab}')
                break
        else:
            if lab == 'floor' and sc in old_floor:
                rows.append({**old_floor[sc], 'run': 'benches/sim/bench.json of commit 696632e (the floor does not run the binary)'})
                where.setdefault('696632e', []).append(f'{sc}/floor')
md = bench.table(rows, labels, True)
commit = subprocess.run(['git', 'rev-parse', '--short', 'HEAD'], cwd=R, capture_output=True, text=True).stdout.strip()
meta = {'merged_by': 'a one-off merge of four scripts/bench_sim runs of 2026-12-18 (each cell names its run in rows[].run)',
        'runs': {k: len(v) for k, v in where.items()}, 'commit_at_merge': commit,
        'commands': ['scripts/bench_sim --no-plots --scenarios ci_short clutter_unseen (fitted was then the default; relabelled)',
                     'scripts/bench_sim --no-plots --scenarios far_circle ...',
                     'scripts/bench_sim --no-plots --no-floor --models siamese --scenarios <the other seven>',
                     'scripts/bench_sim --no-plots --no-floor --no-ideal --models baseline --estimators area --scenarios <the other seven>'],
        'paper': PAPER, 'goal': GOAL}
(R / 'benches/sim/bench.json').write_text(json.dumps({'meta': meta, 'rows': rows}, indent=2) + '\n')
note = (f"Each cell: {' / '.join(labels + ['floor'])}. NAME = the model with range from area and one blob area gain (the default), "
        "NAME:fitted = the same model with its fitted range model (blob features -> silhouette pixels, followerml rangefit; "
        "baseline:fitted was run on three scenarios only, '-' elsewhere); ideal = the real binary with exact segmentation (flat "
        "background, uniformly dark leader, a threshold 'model': what localisation, the filter and the control law cost); "
        "floor = ground-truth controller (what the airframe and the control law alone cost; on seven scenarios from the "
        "previous table, since it does not run the binary). greenscreen_circle flies cut-outs of the authors' greenscreen "
        "video that the shipped models trained on (every fold block): its figures are in-training, not held out. "
        f"Paper: track {PAPER['track_error_mean_m'] * 100:.0f} cm, localisation {PAPER['localization_error_mean_m'] * 100:.0f} cm; "
        f"goal: {GOAL['track_error_mean_m'] * 100:.0f} cm, {GOAL['localization_error_mean_m'] * 100:.0f} cm. "
        "Four runs of scripts/bench_sim on 2026-12-18, merged (benches/sim/bench.json: meta, and rows[].run for each cell).")
(R / 'benches/sim/bench.md').write_text(md + "\n\n" + note + "\n")
print(md)
print(meta['runs'])
