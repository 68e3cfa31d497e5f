"""height-fog-noise seeds in the order given, each case's records appended to a JSON-lines file as
it finishes (benchmarks/stability.run_seed, the default method):

    python benchmarks/stability_seeds.py RECORDS.jsonl 8,3,0"""
import json, pathlib, sys, time, types
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import stability
out = pathlib.Path(sys.argv[1]); seeds = [int(s) for s in sys.argv[2].split(",")]
for seed in seeds:
    t = time.perf_counter()
    records = stability.run_seed("height-fog-noise", seed, ["least-squares"])
    with out.open("a") as f:
        for r in records:
            f.write(json.dumps(r) + "\n")
    print(seed, f"{time.perf_counter() - t:.0f} s", {k: records[0].get(k) for k in ("status", "max_z", "max_error")}, flush=True)
