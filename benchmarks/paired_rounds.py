"""Two benchmark folders paired by round (same seed and round id, hence the same scene): successes of B - A.

Usage: python benchmarks/paired_rounds.py FOLDER_A FOLDER_B (prints the mean +- s.e. difference per round,
rounds better / worse / equal, the Wilcoxon signed-rank p when scipy is there, and each folder's totals).
"""
import csv, sys, statistics, math, collections
a, b = sys.argv[1], sys.argv[2]
def rounds(d):
    return {(r['seed'], r['round_id']): r for r in csv.DictReader(open(d + '/rounds.csv'))}
def grasps(d):
    return list(csv.DictReader(open(d + '/grasps.csv')))
ra, rb = rounds(a), rounds(b)
keys = sorted(set(ra) & set(rb))
assert all(ra[k]['scene_seed'] == rb[k]['scene_seed'] for k in keys)
d = [int(rb[k]['n_successes']) - int(ra[k]['n_successes']) for k in keys]
n = len(d); m = statistics.mean(d); se = statistics.stdev(d) / math.sqrt(n)
print(f"{n} paired rounds: B - A = {m:+.2f} +- {se:.2f} successes per round; better {sum(x > 0 for x in d)}, worse {sum(x < 0 for x in d)}, equal {sum(x == 0 for x in d)}")
try:
    from scipy.stats import wilcoxon
    nz = [x for x in d if x != 0]
    print("Wilcoxon p =", wilcoxon(nz).pvalue if nz else float('nan'))
except ImportError:
    pass
for name, dd in ((a, ra), (b, rb)):
    g = grasps(name)
    na = sum(int(r['n_attempts']) for r in dd.values()); ns = sum(int(r['n_successes']) for r in dd.values())
    print(name, 'attempts', na, 'successes', ns, 'GSR %.1f' % (100 * ns / na), 'planning median %.3f' % statistics.median(float(x['planning_time_s']) for x in g),
          dict(collections.Counter(x['reason'] for x in g)))
