"""Moving clutter of the kinds the paper names: other robots, a passing hand, short-lived blobs.

Robots and hands persist across the two frames of a pair and move between them (the hinge loss
has to learn to reject them); short-lived blobs exist in one frame only, which is exactly the
clutter that the temporal Siamese loss is meant to suppress. Each item draws itself onto a float
gray image in [0, 1] (320 x 240) at a frame offset ``k``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

W, H = 320, 240


def _blend(img: np.ndarray, layer: np.ndarray, gray: float, blur: float) -> None:
    a = layer.astype(np.float32)
    if blur > 0:
        a = cv2.GaussianBlur(a, (0, 0), blur)
    img *= 1.0 - a
    img += a * gray


@dataclass
class Robot:
    """A ground robot seen from the side: chassis, wheels, a mast with a sensor head."""

    x: float
    y: float
    vx: float
    vy: float
    size: float  # chassis width in px
    gray: float
    wheel_gray: float

    def draw(self, img: np.ndarray, k: int) -> None:
        x, y, s = self.x + self.vx * k, self.y + self.vy * k, self.size
        body = np.zeros(img.shape, np.float32)
        p0 = (int(x - s / 2), int(y - s * 0.3))
        p1 = (int(x + s / 2), int(y + s * 0.1))
        cv2.rectangle(body, p0, p1, 1.0, -1)
        cv2.rectangle(body, (int(x - s * 0.05), int(y - s * 0.7)), (int(x + s * 0.05), p0[1]), 1.0, -1)
        cv2.circle(body, (int(x), int(y - s * 0.75)), max(1, int(s * 0.12)), 1.0, -1)
        _blend(img, body, self.gray, 0.7)
        wheels = np.zeros(img.shape, np.float32)
        for fx in (-0.35, 0.35):
            cv2.circle(wheels, (int(x + fx * s), int(y + s * 0.15)), max(1, int(s * 0.16)), 1.0, -1)
        _blend(img, wheels, self.wheel_gray, 0.7)


@dataclass
class Hand:
    """A hand passing in front of the camera: palm and fingers, blurred by motion."""

    x: float
    y: float
    vx: float
    vy: float
    size: float
    angle: float
    gray: float

    def draw(self, img: np.ndarray, k: int) -> None:
        x, y, s = self.x + self.vx * k, self.y + self.vy * k, self.size
        layer = np.zeros(img.shape, np.float32)
        deg = math.degrees(self.angle)
        cv2.ellipse(layer, (int(x), int(y)), (int(s * 0.5), int(s * 0.4)), deg, 0, 360, 1.0, -1)
        for j, off in enumerate((-0.3, -0.1, 0.1, 0.3)):
            ln = s * (0.75 if j in (1, 2) else 0.6)
            ca, sa = math.cos(self.angle), math.sin(self.angle)
            bx, by = x + ca * s * 0.4 - sa * off * s, y + sa * s * 0.4 + ca * off * s
            ex, ey = bx + ca * ln, by + sa * ln
            cv2.line(layer, (int(bx), int(by)), (int(ex), int(ey)), 1.0, max(1, int(s * 0.14)))
        # Forearm towards the edge.
        cv2.line(layer, (int(x), int(y)), (int(x - math.cos(self.angle) * s * 3),
                                            int(y - math.sin(self.angle) * s * 3)), 1.0,
                 max(1, int(s * 0.7)))
        _blend(img, layer, self.gray, 1.5 + abs(self.vx) * 0.1)


@dataclass
class Blob:
    """A bright or dark blob that exists only at frame offset ``only_k`` (short-lived clutter)."""

    x: float
    y: float
    rx: float
    ry: float
    angle: float
    gray: float
    only_k: int

    def draw(self, img: np.ndarray, k: int) -> None:
        if k != self.only_k:
            return
        layer = np.zeros(img.shape, np.float32)
        cv2.ellipse(layer, (int(self.x), int(self.y)), (max(1, int(self.rx)), max(1, int(self.ry))),
                    math.degrees(self.angle), 0, 360, 1.0, -1)
        _blend(img, layer, self.gray, max(0.5, 0.2 * min(self.rx, self.ry)))


@dataclass
class Person:
    """A person in the room: head, torso, arms and legs, walking slowly (a large dark distractor)."""

    x: float
    y: float  # feet
    vx: float
    height: float  # px
    gray: float
    arm_angle: float

    def draw(self, img: np.ndarray, k: int) -> None:
        x, y, s = self.x + self.vx * k, self.y, self.height
        layer = np.zeros(img.shape, np.float32)
        cv2.circle(layer, (int(x), int(y - s * 0.92)), max(1, int(s * 0.07)), 1.0, -1)
        cv2.rectangle(layer, (int(x - s * 0.11), int(y - s * 0.83)), (int(x + s * 0.11), int(y - s * 0.45)), 1.0, -1)
        for side in (-1, 1):
            cv2.line(layer, (int(x + side * s * 0.06), int(y - s * 0.47)), (int(x + side * s * 0.08), int(y)), 1.0,
                     max(1, int(s * 0.07)))
            a = self.arm_angle * side
            cv2.line(layer, (int(x + side * s * 0.11), int(y - s * 0.8)),
                     (int(x + side * s * (0.11 + 0.3 * math.sin(abs(a)))), int(y - s * (0.8 - 0.3 * math.cos(a)))),
                     1.0, max(1, int(s * 0.05)))
        _blend(img, layer, self.gray, 1.0)


@dataclass
class Portrait:
    """A person close to the camera, head and shoulders (the one who holds or flies the leader):
    a face, a dark hair cap over its top, a neck and a torso running off the bottom of the
    image, each in its own gray, drifting a little between the two frames. The first long-trained
    models fired on exactly this, the hair and the shaded face, in half of the labelled webcam
    frames; the far `Person` is a uniform silhouette with a head of a few pixels."""

    x: float  # head centre, px (320x240 work image)
    y: float
    vx: float  # px per frame
    vy: float
    head_r: float  # head half-width, px
    face_gray: float
    hair_gray: float
    hair_frac: float  # share of the head's height the hair covers, from the top
    torso_gray: float
    tilt: float  # head tilt, radians
    # Style 2 (BankSpec.portrait_style): a beard over the lower face and glasses. The holder in the
    # authors' webcam clip has both, and the capture-recipe models fired on his head in most frames.
    beard_frac: float = 0.0  # share of the head's height the beard covers, from the chin; 0: none
    beard_gray: float = 0.0
    glasses: int = 0  # 0: none, 1: rims, 2: dark lenses

    def draw(self, img: np.ndarray, k: int) -> None:
        x, y, r = self.x + self.vx * k, self.y + self.vy * k, self.head_r
        ry = r * 1.3
        torso = np.zeros(img.shape, np.float32)
        top = int(y + ry * 1.5)
        cv2.ellipse(torso, (int(x), int(top + r * 3.2)), (max(1, int(r * 3.2)), max(1, int(r * 3.2))), 0, 180, 360,
                    1.0, -1)
        cv2.rectangle(torso, (int(x - r * 3.2), int(top + r * 3.2)), (int(x + r * 3.2), H + 10), 1.0, -1)
        _blend(img, torso, self.torso_gray, 1.0)
        neck = np.zeros(img.shape, np.float32)
        cv2.rectangle(neck, (int(x - r * 0.45), int(y + ry * 0.6)), (int(x + r * 0.45), top + int(r * 0.8)), 1.0, -1)
        _blend(img, neck, self.face_gray * 0.85, 1.0)
        deg = math.degrees(self.tilt)
        face = np.zeros(img.shape, np.float32)
        cv2.ellipse(face, (int(x), int(y)), (max(1, int(r)), max(1, int(ry))), deg, 0, 360, 1.0, -1)
        _blend(img, face, self.face_gray, 1.0)
        if self.beard_frac > 0:
            beard = np.zeros(img.shape, np.float32)
            cv2.ellipse(beard, (int(x), int(y)), (max(1, int(r * 1.04)), max(1, int(ry * 1.04))), deg, 0, 360,
                        1.0, -1)
            beard[:max(0, int(y + ry * 1.04 - 2 * ry * 1.04 * self.beard_frac))] = 0.0
            _blend(img, beard, self.beard_gray, 1.0)
        # Hair: the head's ellipse above a line hair_frac of the way down, slightly larger.
        hair = np.zeros(img.shape, np.float32)
        cv2.ellipse(hair, (int(x), int(y)), (max(1, int(r * 1.08)), max(1, int(ry * 1.08))), deg, 0, 360, 1.0, -1)
        cut = int(y - ry * 1.08 + 2 * ry * 1.08 * self.hair_frac)
        hair[max(0, cut):] = 0.0
        _blend(img, hair, self.hair_gray, 1.0)
        # Eyes and mouth: small dark marks, the texture of a face.
        marks = np.zeros(img.shape, np.float32)
        for side in (-1, 1):
            cv2.circle(marks, (int(x + side * r * 0.4), int(y)), max(1, int(r * 0.12)), 1.0, -1)
        cv2.line(marks, (int(x - r * 0.3), int(y + ry * 0.5)), (int(x + r * 0.3), int(y + ry * 0.5)), 1.0,
                 max(1, int(r * 0.08)))
        if self.glasses:
            for side in (-1, 1):
                cv2.circle(marks, (int(x + side * r * 0.4), int(y)), max(1, int(r * 0.3)), 1.0,
                           -1 if self.glasses == 2 else max(1, int(r * 0.1)))
            cv2.line(marks, (int(x - r * 0.12), int(y)), (int(x + r * 0.12), int(y)), 1.0, max(1, int(r * 0.08)))
        _blend(img, marks, self.hair_gray, 1.0)


@dataclass
class StaticShape:
    """A dark static object (a box, a bag, a monitor, a chair back): identical in both frames."""

    x: float
    y: float
    w: float
    h: float
    gray: float
    round: bool

    def draw(self, img: np.ndarray, k: int) -> None:
        layer = np.zeros(img.shape, np.float32)
        if self.round:
            cv2.ellipse(layer, (int(self.x), int(self.y)), (max(1, int(self.w / 2)), max(1, int(self.h / 2))),
                        0, 0, 360, 1.0, -1)
        else:
            cv2.rectangle(layer, (int(self.x - self.w / 2), int(self.y - self.h / 2)),
                          (int(self.x + self.w / 2), int(self.y + self.h / 2)), 1.0, -1)
        _blend(img, layer, self.gray, 0.7)


Item = Robot | Hand | Blob | Person | Portrait | StaticShape


def random_clutter(rng: np.random.Generator, d: int) -> list[Item]:
    """A random set of clutter items for a pair whose partner is at offset ``d`` (+-1)."""
    items: list[Item] = []
    if rng.random() < 0.35:
        for _ in range(int(rng.integers(1, 3))):
            items.append(Robot(float(rng.uniform(0, W)), float(rng.uniform(H * 0.3, H)),
                               float(rng.normal(0, 4)), float(rng.normal(0, 1)),
                               float(rng.uniform(15, 90)), float(rng.uniform(0.05, 0.95)),
                               float(rng.uniform(0.0, 0.3))))
    if rng.random() < 0.2:
        items.append(Hand(float(rng.uniform(0, W)), float(rng.uniform(0, H)),
                          float(rng.normal(0, 15)), float(rng.normal(0, 8)),
                          float(rng.uniform(40, 120)), float(rng.uniform(0, 2 * math.pi)),
                          float(rng.uniform(0.45, 0.9))))
    if rng.random() < 0.6:
        for _ in range(int(rng.integers(1, 4))):
            r = float(rng.uniform(3, 35))
            items.append(Blob(float(rng.uniform(0, W)), float(rng.uniform(0, H)), r,
                              r * float(rng.uniform(0.3, 1.0)), float(rng.uniform(0, math.pi)),
                              float(rng.choice([rng.uniform(0.0, 0.15), rng.uniform(0.85, 1.0)])),
                              int(rng.choice([0, d]))))
    return items


def random_portrait(rng: np.random.Generator, style: int = 1) -> Portrait:
    """A near person anywhere across the image, head 25-110 px tall at 320x240 (10-33 px at 96x72).
    Style 2 adds a beard to half of them and glasses to 40 % (rims or dark lenses, one in two),
    drawn after style 1's values so that those stay as they were."""
    r = float(rng.uniform(10, 42))
    p = Portrait(float(rng.uniform(-r, W + r)), float(rng.uniform(r, H * 0.75)),
                 float(rng.normal(0, 2)), float(rng.normal(0, 1)), r,
                 float(rng.uniform(0.25, 0.8)), float(rng.uniform(0.0, 0.25)), float(rng.uniform(0.25, 0.6)),
                 float(rng.uniform(0.1, 0.8)), float(rng.normal(0, 0.15)))
    if style >= 2:
        beard, beard_frac, beard_gray = rng.random() < 0.5, float(rng.uniform(0.25, 0.55)), float(rng.uniform(0.0, 0.3))
        p.beard_frac, p.beard_gray = (beard_frac, beard_gray) if beard else (0.0, 0.0)
        p.glasses = int(rng.random() < 0.4) * (1 + int(rng.random() < 0.5))
    return p


def hard_negatives(rng: np.random.Generator, portrait_frac: float = 0.0, portrait_style: int = 1) -> list[Item]:
    """People and dark static objects: what the first models fired on in real rooms. With
    ``portrait_frac`` > 0, that share of scenes also has a near person (:class:`Portrait`, in
    ``portrait_style``); at 0 the generator draws exactly what it drew before portraits existed
    (banks keep their bits)."""
    items: list[Item] = []
    if portrait_frac > 0 and rng.random() < portrait_frac:
        items.append(random_portrait(rng, portrait_style))
    if rng.random() < 0.25:
        items.append(Person(float(rng.uniform(0, W)), float(rng.uniform(H * 0.6, H * 1.3)),
                            float(rng.normal(0, 2)), float(rng.uniform(80, 400)),
                            float(rng.uniform(0.0, 0.5)), float(rng.uniform(0.1, 1.2))))
    if rng.random() < 0.5:
        for _ in range(int(rng.integers(1, 4))):
            items.append(StaticShape(float(rng.uniform(0, W)), float(rng.uniform(0, H)),
                                     float(rng.uniform(5, 60)), float(rng.uniform(5, 60)),
                                     float(rng.uniform(0.0, 0.2)), bool(rng.integers(2))))
    return items
