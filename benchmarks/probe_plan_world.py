"""Plan time of one distributor inside the in-process World on a real fire: 3000 agents, a
10 fire-unit fire with 30 hotspots on a 1024-cell grid, the scripted teacher flying, 120 s
(8 report rounds); prints the CPU seconds of each round's `plan_round` and a cProfile of the
run. `python benchmarks/probe_plan_world.py exact|lsap|astar|rules [SECONDS]` (SECONDS of
world time, default 120; fewer for a quick look). A probe, not a benchmark
with --quick: it shows what the synthetic instances of bench_assign.py do not (docs/benchmarks.md,
"On a real fire").
"""
import time, sys, cProfile, pstats
from firefleet.world import World, WorldConfig, TeacherPolicies
from sim.scenario import ScenarioConfig
import ground_station.phase1.planner as planner
dist = sys.argv[1]
seconds = float(sys.argv[2]) if len(sys.argv) > 2 else 120.0
times = []
orig = planner.plan_round
def timed(*a, **k):
    t = time.process_time(); r = orig(*a, **k); times.append(time.process_time() - t); return r
import firefleet.world as fw
fw.plan_round = timed
sc = ScenarioConfig(seed=1, fire_units=10, hotspots=30, grid_cells=1024)
w = World(sc, TeacherPolicies(), WorldConfig(agents=3000, seed=1, distributor=dist))
prof = cProfile.Profile()
prof.enable()
w.run(seconds)
prof.disable()
print(dist, ["%.2f" % t for t in times], "total %.2f s, max %.2f s" % (sum(times), max(times, default=0.0)))
pstats.Stats(prof).sort_stats("cumulative").print_stats(18)
