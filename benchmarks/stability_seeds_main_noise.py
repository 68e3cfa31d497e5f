"""benchmarks/stability_seeds.py with main's noise (issue 19c's change undone in-process): noise_level's median reading
without the step, and the fit's sigma that noise alone (Target.error = noise)."""
import runpy, sys
from usdfog import images
plain = images.noise_level
images.noise_level = lambda display, clipped=None, step=0.0: plain(display, clipped)
images.Target.error = property(lambda self: self.noise)
sys.argv = sys.argv[:1] + sys.argv[1:]
runpy.run_path(str(__import__("pathlib").Path(__file__).resolve().parent / "stability_seeds.py"), run_name="__main__")
