"""Brax's interactive MuJoCo viewer (`brax.io.html`) as one HTML file that opens offline.

`brax.io.html.render` writes a page whose scripts come from CDNs: three.js 0.150.1 (and its OrbitControls
addon) and es-module-shims 1.6.3 from unpkg, lil-gui 0.18.0 and brax's own `viewer.js` from jsdelivr, and
pako 2.1.0 from unpkg. `offline_html` renders brax's page and replaces every one of those URLs with a
`data:` URL of a local copy, so the file needs no network and no web server (module scripts loaded from
`file://` URLs would be refused by browsers; `data:` URLs are not):
- three.js, OrbitControls, lil-gui and pako are vendored in `cpig_jax/viz/viewer_js/` (from their npm
  packages, licences beside them; VENDORED lists the versions brax's template names);
- brax's `viewer.js`, `animator.js`, `selector.js` and `system.js` are read from the installed brax wheel
  (its version is the one the page was rendered by). Their relative imports (`./animator.js`) cannot be
  resolved from a `data:` URL, so they become import-map names (`brax-viewer/animator.js`);
- es-module-shims (an import-map polyfill for browsers older than 2023) is left out: every current
  browser has import maps.
A brax version whose template loads anything else is refused with the URL it names, so a page never
silently depends on the network.
"""

from __future__ import annotations

import base64
import copy
import re
import warnings
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

VENDOR_DIR = Path(__file__).resolve().parent / "viewer_js"
# brax's template URL -> the vendored file that replaces it (None: the tag is dropped).
VENDORED = {
    "https://unpkg.com/three@0.150.1/build/three.module.js": "three.module.js",
    "https://unpkg.com/pako@2.1.0/dist/pako.min.js": "pako.min.js",
    "https://cdn.jsdelivr.net/npm/lil-gui@0.18.0/+esm": "lil-gui.esm.min.js",
}
ADDONS_PREFIX = "https://unpkg.com/three@0.150.1/examples/jsm/"
ADDONS = {"controls/OrbitControls.js": "OrbitControls.js"}  # the three addons brax's viewer imports
SHIMS_TAG = '<script async src="https://unpkg.com/es-module-shims@1.6.3/dist/es-module-shims.js"></script>'
BRAX_JS = ("viewer.js", "animator.js", "selector.js", "system.js")
LOCAL_VIEWER_URL = "cpig-local-viewer"  # placeholder for brax's viewer.js URL, replaced below
FRAMES_HOOK = """
    <script type="module">
      // cpig_jax: record what the viewer loaded, for tests and for a reader of the DOM.
      import {createTrajectory} from 'brax-viewer/system.js';
      const el = document.getElementById("brax-viewer");
      el.dataset.frames = system.states.x.length;
      el.dataset.duration = createTrajectory(system).duration;
      el.dataset.loaded = el.querySelector("canvas") !== null;
    </script>
"""


def data_url(text: str, mime: str = "text/javascript") -> str:
    return f"data:{mime};base64,{base64.b64encode(text.encode()).decode('ascii')}"


def _brax_js(name: str) -> str:
    """One of brax's viewer modules from the installed wheel, relative imports made import-map names."""
    text = (resources.files("brax") / "visualizer" / "js" / name).read_text()
    return re.sub(r"""from\s+'\./([\w.]+)'""", r"from 'brax-viewer/\1'", text)


def localize(html: str) -> str:
    """Brax's rendered page with every CDN URL replaced by a `data:` URL of a local copy (module doc)."""
    if SHIMS_TAG not in html:
        raise RuntimeError("brax's viewer template changed: its es-module-shims tag is not where expected")
    html = html.replace(SHIMS_TAG, "")
    for url, name in VENDORED.items():
        if url not in html:
            raise RuntimeError(f"brax's viewer template no longer loads {url}; update cpig_jax/viz/viewer.py")
        html = html.replace(url, data_url((VENDOR_DIR / name).read_text()))
    addons = f'"three/addons/": "{ADDONS_PREFIX}"'
    if addons not in html:
        raise RuntimeError(f"brax's viewer template no longer maps three/addons/ to {ADDONS_PREFIX}")
    entries = [f'"three/addons/{k}": "{data_url((VENDOR_DIR / v).read_text())}"' for k, v in ADDONS.items()]
    entries += [f'"brax-viewer/{name}": "{data_url(_brax_js(name))}"' for name in BRAX_JS]
    html = html.replace(addons, ",\n        ".join(entries))
    html = html.replace(f'"{LOCAL_VIEWER_URL}"', f'"{data_url(_brax_js("viewer.js"))}"')
    html = html.replace("</body>", FRAMES_HOOK + "  </body>", 1)
    left = sorted(set(re.findall(r"https?://[^\s\"'<>)]+", html)))
    if left:
        raise RuntimeError(
            f"the viewer page would still load {', '.join(left)}; update cpig_jax/viz/viewer.py"
        )
    return html


class _Pose:
    """The part of a brax State that `brax.io.json.dumps` reads: `x.pos` [links, 3], `x.rot` [links, 4]."""

    def __init__(self, transform: Any):
        self.x = transform


def offline_html(mj_model: Any, xpos: np.ndarray, xquat: np.ndarray, dt: float, height: int = 480) -> str:
    """The viewer page for frames of body poses `xpos` [T, nbody, 3], `xquat` [T, nbody, 4] (world body
    first, as in MjData), played at `dt` seconds per frame.

    The brax System is built from a copy of `mj_model` whose timestep is `dt`: the viewer spaces frames by
    the System's timestep, and a frame here is one env step (frame_skip physics steps).
    """
    from brax.base import Transform
    from brax.io import html as brax_html
    from brax.io import mjcf

    model = copy.copy(mj_model)
    model.opt.timestep = dt
    with (
        warnings.catch_warnings()
    ):  # brax warns that its own pipelines are unmaintained; only its viewer is used
        warnings.simplefilter("ignore", UserWarning)
        system = mjcf.load_model(model)
    states = [_Pose(Transform(pos=p[1:], rot=q[1:])) for p, q in zip(xpos, xquat, strict=True)]
    page = brax_html.render(system, states, height=height, colab=False, base_url=LOCAL_VIEWER_URL)
    return localize(page)
