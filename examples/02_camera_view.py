"""The camera view: what the drone's forward camera sees along a run, and whether the tags are found.

    python examples/02_camera_view.py --out views/

Each point of interest carries an AprilTag 36h11 marker. ``visplan.render.Renderer`` draws the
scenario (workspace, obstacle prisms, tags) as the AI-deck's grey camera sees it from a state
``[x, y, z, yaw]``, here with the real lens's distortion. For a few states along a CVF run this
script saves the view, runs OpenCV's tag detector on it (``visplan.crosscheck.detect_tags``) and
prints what the geometry says the detector must find (``expected_tag_views``: visible, hidden,
or marginal when the tag is small, cut by the image border or partly hidden). A tag the geometry
calls visible and the detector misses would be a bug in one of the two.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

import visplan
from visplan.camera import AI_DECK_DISTORTION
from visplan.crosscheck import detect_tags, expected_tag_views, tag_detector
from visplan.render import Renderer
from visplan.scenario import load_bundled_scenario


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="fig11_one_obstacle", help="a bundled scenario")
    parser.add_argument("--views", type=int, default=4, help="how many states along the run")
    parser.add_argument("--out", type=Path, default=Path("views"), help="folder for the PNG images")
    args = parser.parse_args(argv)
    scn = load_bundled_scenario(args.scenario)
    traj = visplan.simulate(scn)
    renderer = Renderer(scn, distortion=AI_DECK_DISTORTION)
    detector = tag_detector()
    args.out.mkdir(parents=True, exist_ok=True)
    missed = 0
    for k in np.linspace(0, len(traj.t) - 1, args.views).astype(int):
        y = traj.state[k]
        image = renderer.render(y)
        found = detect_tags(detector, image)
        path = args.out / f"view_{k:05d}.png"
        cv2.imwrite(str(path), image)
        print(f"t = {traj.t[k]:5.2f} s, state {np.round(y, 2).tolist()}: wrote {path}")
        for entry in expected_tag_views(scn, y, traj.active_pois[k], renderer.pinhole):
            hit = scn.poi(entry["poi"]).tag_id in found
            missed += entry["expect"] == "visible" and not hit
            print(f"  {entry['poi']}: geometry says {entry['expect']} ({entry['reason']}, "
                  f"{entry['width_px']:.0f} px wide); detector {'found' if hit else 'did not find'} it")
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main())
