"""Reference values for the camera tests, computed by polanalyser and OpenCV (not by polsun).

Run in a throw-away venv with the references' own tools (polsun does not depend on them):

    python -m venv /tmp/pa-venv
    /tmp/pa-venv/bin/pip install polanalyser==3.0.0 numpy opencv-python-headless matplotlib
    git --git-dir=<polanalyser>/.git show 74af1b6:images/polarizer_IMX250MZR.png > /tmp/polarizer.png
    /tmp/pa-venv/bin/python test/data/make_references.py /tmp/polarizer.png

Writes, beside this file: imx250mzr_polarizer_crop.npy (a 64 × 64 crop of the raw mosaic),
imx250mzr_polarizer_crop_polanalyser.npz (polanalyser's AoLP and DoLP of its 32 × 32
superpixels) and opencv_projections.json (pixels of rays through cv2.projectPoints and
cv2.fisheye.projectPoints). See README.md.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import polanalyser as pa

HERE = Path(__file__).resolve().parent
CROP = (1056, 1168, 64)
"""Row and column of the crop's top-left pixel (both even: the mosaic's layout is kept), side."""


def polanalyser_reference(png: Path) -> None:
    raw = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
    row, column, side = CROP
    crop = raw[row:row + side, column:column + side]
    np.save(HERE / "imx250mzr_polarizer_crop.npy", crop)
    # polanalyser's own demosaicing decides where each angle is: on its native pixels a
    # demosaiced channel equals the raw value, elsewhere it is interpolated. It runs on the crop
    # with a margin, since OpenCV's demosaicing treats the image border differently.
    margin = 8
    wider = raw[row - margin:row + side + margin, column - margin:column + side + margin]
    demosaiced = [image[margin:margin + side, margin:margin + side]
                  for image in pa.demosaicing(wider, pa.COLOR_PolarMono)]
    native = []
    for image in demosaiced:
        agree = [np.mean(image[p::2, q::2] == crop[p::2, q::2]) for p in (0, 1) for q in (0, 1)]
        position = int(np.argmax(agree))
        assert agree[position] == 1.0 and sorted(agree)[-2] < 0.5, agree
        native.append(image[position // 2::2, position % 2::2].astype(np.float64))
    stokes = pa.calcStokes(native, np.deg2rad([0, 45, 90, 135]))
    np.savez(HERE / "imx250mzr_polarizer_crop_polanalyser.npz", aolp=pa.cvtStokesToAoLP(stokes),
             dolp=pa.cvtStokesToDoLP(stokes))


def opencv_reference() -> None:
    rng = np.random.default_rng(7)
    k = np.array([[620.0, 0.0, 330.5], [0.0, 615.0, 241.0], [0.0, 0.0, 1.0]])
    cases = []
    # rays within 40° of the axis for the pinhole, 80° for the fisheye (OpenCV's atan(r) form)
    for model, d, max_angle in (("plumb_bob", [-0.28, 0.09, 0.0012, -0.0008, -0.012], 40.0),
                                ("equidistant", [0.05, -0.012, 0.003, -0.0004], 80.0)):
        theta = np.radians(max_angle) * np.sqrt(rng.random(20))
        azimuth = 2.0 * np.pi * rng.random(20)
        rays = np.stack([np.sin(theta) * np.cos(azimuth), np.sin(theta) * np.sin(azimuth), np.cos(theta)], -1)
        points = rays.reshape(-1, 1, 3)
        if model == "plumb_bob":
            pixels, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), k, np.array(d))
        else:
            pixels, _ = cv2.fisheye.projectPoints(points, np.zeros(3), np.zeros(3), k, np.array(d))
        cases.append({"distortion_model": model, "k": k.reshape(-1).tolist(), "d": d,
                      "rays": rays.tolist(), "pixels": pixels.reshape(-1, 2).tolist()})
    (HERE / "opencv_projections.json").write_text(json.dumps({"opencv": cv2.__version__, "cases": cases}))


if __name__ == "__main__":
    polanalyser_reference(Path(sys.argv[1]))
    opencv_reference()
