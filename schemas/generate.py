"""Regenerate plugInfo.json and generatedSchema.usda from schema.usda.

    python schemas/generate.py [OUTDIR]

usdGenSchema ships in usd-core as a module only and needs jinja2 (the
`dev` extra). Its plugInfo.json carries build-system placeholders; a
codeless resource plugin wants them gone, with Root and ResourcePath at the
plugInfo's own folder.
"""

import json
import pathlib
import shutil
import subprocess
import sys
import tempfile

HERE = pathlib.Path(__file__).resolve().parent
GENERATED = ("plugInfo.json", "generatedSchema.usda")


def generate(outdir: pathlib.Path) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run(
            [sys.executable, "-m", "pxr.Usd.usdGenSchema", str(HERE / "schema.usda"), tmp],
            check=True, capture_output=True, text=True)
        info_path = pathlib.Path(tmp, "plugInfo.json")
        # usdGenSchema writes a '#' comment header, which json cannot read.
        text = "".join(l for l in info_path.read_text().splitlines(True) if not l.startswith("#"))
        info = json.loads(text)
        for plugin in info["Plugins"]:
            plugin.pop("LibraryPath", None)
            plugin["Root"] = "."
            plugin["ResourcePath"] = "."
        info_path.write_text(json.dumps(info, indent=4, sort_keys=True) + "\n")
        outdir.mkdir(parents=True, exist_ok=True)
        for name in GENERATED:
            shutil.copyfile(pathlib.Path(tmp, name), outdir / name)


if __name__ == "__main__":
    generate(pathlib.Path(sys.argv[1]) if len(sys.argv) > 1 else HERE)
