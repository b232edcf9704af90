"""SIFT features and verified matches of an image folder, in COLMAP's database, on the CPU.

The database is COLMAP's own (``PROJECT_DIR/database.db``): its images,
cameras, rigs and frames are written by ``pycolmap.import_images``, SIFT by
OpenCV with COLMAP's settings (:mod:`.opencv_sift`, about 4x faster than
COLMAP's CPU extractor; ``extractor="colmap"`` runs
``pycolmap.extract_features`` instead), and the matches by faiss' nearest
neighbours with COLMAP's ratio test, distance and cross-check then COLMAP's
two-view verification (:mod:`.fast_matching`: ``fast``, every pair, and
``auto`` up to 100 images; ``retrieval``, pairs by image retrieval, and ``auto``
above), or by pycolmap's own ``match_exhaustive`` / ``match_sequential``
(``--matcher exhaustive`` / ``sequential``, the reference path), so every
later stage and COLMAP itself read the same file. Sequential matching pairs each image with its next ``sequential_overlap`` ones and
COLMAP's quadratic offsets (i + 2^k), then closes loops without a
vocabulary tree: up to ``loop_key_images`` evenly spaced key images (every
ceil(N / 50)-th in name order) are matched with one another
(:func:`loop_closure_pairs`, at most 1225 pairs), so an orbit's last views
meet its first ones. Images are grouped by size, one camera per group (COLMAP's
``CameraMode.SINGLE`` per group): one camera has one size. The image ids are
then renumbered in (camera, name) order (``io/project_db``): COLMAP gives
them in the order its threads finish, and its matcher orders a pair by id,
so the same folder and ``--seed`` gave other matches. A group with too
few images for self-calibration is reported and not extracted. Files that
OpenCV cannot decode are skipped with a warning before COLMAP sees them, so
COLMAP is only ever given an explicit list of readable images. Keypoints
in the database are in COLMAP's pixel convention (centre of the top-left
pixel at (0.5, 0.5)), also with ``max_image_size`` (they are rescaled to
the full image).

pycolmap offers no per-image callbacks: COLMAP's extraction is one call per
size group, and its per-image progress comes from COLMAP's own log lines
(:mod:`.colmap_output`); OpenCV's reports each image; matching reports per
stage. The database is not
polled while COLMAP writes it: pycolmap links its own SQLite, and a
connection of Python's sqlite3 opened and closed on the same file in the
same process releases COLMAP's POSIX locks (two SQLite libraries in one
process): a batch run that did so read "database disk image is malformed".
"""

from __future__ import annotations

import logging
import sqlite3
import time
from collections.abc import Callable, Iterator
from contextlib import closing, contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError, NotEnoughViewsError
from ..io.database import size_group_key
from ..io.images import file_damage, map_in_order, read_image
from ..io.project_db import number_images_by_name
from .colmap_output import colmap_lines, processed_file_count
from .fast_matching import FAST_MATCHERS, MatchFigures, faiss_available, match_fast
from .opencv_sift import write_sift_features
from ..progress import Progress

logger = logging.getLogger("selfcal")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".pgm", ".ppm", ".webp")
MATCHERS = ("auto", *FAST_MATCHERS, "exhaustive", "sequential")
EXTRACTORS = ("opencv", "colmap")


@dataclass(frozen=True, kw_only=True)
class FeatureOptions:
    """Extraction and matching settings (COLMAP's defaults unless named here)."""

    matcher: str = "auto"  # "auto": fast up to ``exhaustive_max_images`` images, retrieval above
    exhaustive_max_images: int = 100
    sequential_overlap: int = 10  # each image is matched with this many next ones (and quadratic further ones)
    loop_key_images: int = 50  # sequential: evenly spaced key images matched with one another (0: no loop pairs)
    max_image_size: int = 1600  # longest side (px) at which SIFT runs; keypoints are rescaled to full size
    max_num_features: int = 8192
    extractor: str = "opencv"  # SIFT by OpenCV with COLMAP's settings (:mod:`.opencv_sift`), or "colmap" (its own)
    camera_model: str = "SIMPLE_RADIAL"  # camera written at extraction (COLMAP's default prior f = 1.2 max(w, h))
    min_group_size: int = 3  # images of one size needed for a camera group (self-calibration needs 3 views)
    num_threads: int = -1  # -1: all cores
    colmap_log: bool = False  # let COLMAP's glog output through (the CLI's -v)


@dataclass(frozen=True)
class ImageGroup:
    """Images of one size; ``camera_id`` is the database camera (None when not extracted)."""

    width: int
    height: int
    names: tuple[str, ...]
    camera_id: int | None = None


@dataclass(frozen=True)
class FeatureResult:
    """What the feature stage wrote into ``database_path`` and what it skipped."""

    database_path: Path
    groups: tuple[ImageGroup, ...]
    skipped_groups: tuple[ImageGroup, ...]
    unreadable: tuple[str, ...]
    matcher: str
    extractor: str
    num_images: int
    num_keypoints: int
    keypoints_per_image: dict[str, int]
    num_pairs_matched: int
    num_verified_pairs: int
    scan_seconds: float
    extraction_seconds: float
    matching_seconds: float
    warnings: tuple[str, ...] = field(default_factory=tuple)
    fast_matching: MatchFigures | None = None  # the split of ``fast`` and ``retrieval``; None for pycolmap's

    def matching_figures(self) -> dict:
        """The matching stage of report.json: seconds, matcher, pairs; the split of the fast matchers."""
        out = {"seconds": self.matching_seconds, "matcher": self.matcher, "num_verified_pairs": self.num_verified_pairs}
        f = self.fast_matching
        out.update({"num_pairs": f.num_pairs if f else None,
                    "pair_selection_seconds": f.selection_seconds if f else None,
                    "nn_seconds": f.nn_seconds if f else None,
                    "verification_seconds": f.verification_seconds if f else None})
        return out

    def report(self) -> dict:
        kp = np.array(list(self.keypoints_per_image.values()) or [0])
        return {
            "extractor": self.extractor,
            "matcher": self.matcher,
            "num_images": self.num_images,
            "camera_groups": [{"width": g.width, "height": g.height, "num_images": len(g.names),
                               "camera_id": g.camera_id} for g in self.groups],
            "skipped_groups": [{"width": g.width, "height": g.height, "images": list(g.names)}
                               for g in self.skipped_groups],
            "unreadable": list(self.unreadable),
            "num_keypoints": self.num_keypoints,
            "keypoints_per_image": {"min": int(kp.min()), "median": float(np.median(kp)), "max": int(kp.max())},
            "num_pairs_matched": self.num_pairs_matched,
            "num_verified_pairs": self.num_verified_pairs,
            "seconds": {"scan": self.scan_seconds, "extraction": self.extraction_seconds,
                        "matching": self.matching_seconds,
                        "matching_nn": self.fast_matching.nn_seconds if self.fast_matching else None,
                        "matching_verification": (self.fast_matching.verification_seconds
                                                  if self.fast_matching else None)},
        }


def list_image_files(image_dir: str | Path) -> list[Path]:
    """Image files directly inside ``image_dir`` (by suffix, sorted by name; sub-folders are not searched).

    Raises
    ------
    InputError
        The folder does not exist, is a file, or holds no image files.
    """
    image_dir = Path(image_dir)
    if not image_dir.exists():
        raise InputError(f"image folder not found: {image_dir}")
    if not image_dir.is_dir():
        raise InputError(f"{image_dir} is a file; give the folder that holds the images")
    files = sorted(p for p in image_dir.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES
                   and not p.name.startswith("."))
    if not files:
        raise InputError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {image_dir}")
    return files


def scan_images(files: list[Path], *, workers: int = -1) -> tuple[dict[tuple[int, int], list[str]], list[str],
                                                                   dict[str, str]]:
    """Sizes (w, h) -> names of the files OpenCV decodes, the names of the others, and name -> damage of every
    truncated or damaged JPEG or PNG (:func:`~selfcal_cli.io.images.image_damage`), decoded or not.

    The EXIF orientation is ignored, as COLMAP ignores it, so that the size
    is the one COLMAP will see. ``workers``: decoding threads (-1: all cores).
    """
    import cv2

    groups: dict[tuple[int, int], list[str]] = {}
    unreadable, damaged = [], {}
    flags = cv2.IMREAD_GRAYSCALE | cv2.IMREAD_IGNORE_ORIENTATION
    for f, img, damage in map_in_order(lambda f: (f, read_image(f, flags), file_damage(f)), files, workers=workers):
        if damage is not None:
            damaged[f.name] = damage
        if img is None:
            unreadable.append(f.name)
            continue
        groups.setdefault((int(img.shape[1]), int(img.shape[0])), []).append(f.name)
    return groups, unreadable, damaged


def damage_warnings(unreadable: list[str], damaged: dict[str, str]) -> list[str]:
    """One warning per unreadable or damaged file, naming it and saying whether it is used or skipped. Those of
    damaged files are also logged at once, beside libjpeg's own lines on stderr ("Premature end of JPEG file"),
    which name no file."""
    warnings = [f"skipped {name}: not a readable image" for name in unreadable if name not in damaged]
    for name, damage in damaged.items():
        libjpeg = (" (libjpeg's 'Premature end of JPEG file' or 'Corrupt JPEG data' lines are about it)"
                   if Path(name).suffix.lower() in (".jpg", ".jpeg") else "")
        message = (f"skipped {name}: the file is {damage}" if name in unreadable
                   else f"{name} is {damage}; used as far as it decodes{libjpeg}")
        logger.warning("warning: %s", message)
        warnings.append(message)
    return warnings


@contextmanager
def colmap_logging(verbose: bool) -> Iterator[None]:
    """COLMAP's glog output: everything with ``verbose``, errors only otherwise (restored after)."""
    import pycolmap

    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 0 if verbose else 2
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


def _max_camera_id(database_path: Path) -> int:
    with closing(sqlite3.connect(database_path)) as conn:
        row = conn.execute("SELECT max(camera_id) FROM cameras").fetchone()
    return int(row[0]) if row and row[0] is not None else 0


def _extract_group(database_path: Path, image_dir: Path, group: ImageGroup, options: FeatureOptions,
                   done: int, total: int, progress: Progress | None) -> tuple[ImageGroup, int]:
    """Extract one size group, all images on one new camera (the extractor of ``options.extractor``)."""
    before = _max_camera_id(database_path) if database_path.exists() else 0
    if options.extractor == "colmap":
        _extract_group_colmap(database_path, image_dir, group, options, done, total, progress)
    else:
        _extract_group_opencv(database_path, image_dir, group, options, done, total, progress)
    camera_id = _max_camera_id(database_path)
    done += len(group.names)
    if progress:
        progress("extracting features", done, total)
    return ImageGroup(group.width, group.height, group.names, camera_id if camera_id > before else None), done


def _reader_options(options: FeatureOptions):
    import pycolmap

    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = options.camera_model
    return reader


def _extract_group_colmap(database_path: Path, image_dir: Path, group: ImageGroup, options: FeatureOptions,
                          done: int, total: int, progress: Progress | None) -> None:
    """COLMAP's extractor in one call (per-image progress from COLMAP's log)."""
    import pycolmap

    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = int(options.max_image_size)
    extraction.num_threads = int(options.num_threads)
    extraction.sift.max_num_features = int(options.max_num_features)

    def on_line(line: str) -> None:
        count = processed_file_count(line)
        if count is not None and progress:
            progress("extracting features", done + count, total)

    with colmap_lines(on_line, verbose=options.colmap_log):
        pycolmap.extract_features(database_path, image_dir, image_names=list(group.names),
                                  camera_mode=pycolmap.CameraMode.SINGLE, reader_options=_reader_options(options),
                                  extraction_options=extraction, device=pycolmap.Device.cpu)


def _extract_group_opencv(database_path: Path, image_dir: Path, group: ImageGroup, options: FeatureOptions,
                          done: int, total: int, progress: Progress | None) -> None:
    """COLMAP's image rows (``import_images``), then OpenCV's SIFT into them (:mod:`.opencv_sift`)."""
    import pycolmap

    if not database_path.exists():
        pycolmap.Database.open(database_path).close()  # import_images needs the file; this writes COLMAP's tables
    pycolmap.import_images(database_path, image_dir, camera_mode=pycolmap.CameraMode.SINGLE,
                           image_names=list(group.names), options=_reader_options(options))
    written = 0

    def on_image(name: str, count: int) -> None:
        nonlocal written
        written += 1
        if progress:
            progress("extracting features", done + written, total)

    write_sift_features(database_path, image_dir, list(group.names), max_image_size=int(options.max_image_size),
                        max_num_features=int(options.max_num_features), num_threads=int(options.num_threads),
                        on_image=on_image)


def _database_counts(database_path: Path) -> tuple[dict[str, int], int, int]:
    """Keypoints per image name, pairs with raw matches, pairs with verified inliers."""
    with closing(sqlite3.connect(database_path)) as conn:
        kp = dict(conn.execute(
            "SELECT images.name, COALESCE(keypoints.rows, 0) FROM images "
            "LEFT JOIN keypoints ON images.image_id = keypoints.image_id").fetchall())
        matched = conn.execute("SELECT count(*) FROM matches WHERE rows > 0").fetchone()[0]
        verified = conn.execute("SELECT count(*) FROM two_view_geometries WHERE rows > 0").fetchone()[0]
    return {k: int(v) for k, v in kp.items()}, int(matched), int(verified)


def loop_closure_pairs(names: list[str], *, overlap: int, num_keys: int) -> list[tuple[str, str]]:
    """Pairs of key images (every ceil(N / num_keys)-th name in sorted order) further apart than ``overlap``.

    The pairs sequential matching leaves out: between distant parts of a
    sequence, e.g. the end and the start of an orbit. At most
    num_keys (num_keys - 1) / 2 pairs.

    >>> loop_closure_pairs([f"{i:02d}" for i in range(12)], overlap=3, num_keys=4)
    [('00', '06'), ('00', '09'), ('03', '09')]
    """
    if num_keys < 2 or len(names) < 2:
        return []
    ordered = sorted(names)
    stride = -(-len(ordered) // num_keys)
    keys = list(range(0, len(ordered), stride))
    return [(ordered[a], ordered[b]) for k, a in enumerate(keys) for b in keys[k + 1:] if b - a > overlap]


def _match_loops(database_path: Path, options: FeatureOptions, matching, verification) -> int:
    """Loop-closing pairs among key images (:func:`loop_closure_pairs`) through COLMAP's imported-pairs matcher."""
    import tempfile

    import pycolmap

    with closing(sqlite3.connect(f"{database_path.resolve().as_uri()}?mode=ro", uri=True)) as conn:
        names = [row[0] for row in conn.execute("SELECT name FROM images")]
    pairs = loop_closure_pairs(names, overlap=options.sequential_overlap, num_keys=options.loop_key_images)
    if not pairs:
        return 0
    with tempfile.TemporaryDirectory(prefix="selfcal-loops-") as tmp:
        pair_list = Path(tmp) / "loop_pairs.txt"
        pair_list.write_text("".join(f"{a} {b}\n" for a, b in pairs), encoding="utf-8")
        pairing = pycolmap.ImportedPairingOptions()
        pairing.match_list_path = str(pair_list)
        pycolmap.match_image_pairs(database_path, matching_options=matching, pairing_options=pairing,
                                   verification_options=verification, device=pycolmap.Device.cpu)
    return len(pairs)


def _match(database_path: Path, matcher: str, options: FeatureOptions, rng: np.random.Generator) -> None:
    import pycolmap

    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = int(options.num_threads)
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = int(rng.integers(0, 2**31 - 1))
    if matcher == "exhaustive":
        pycolmap.match_exhaustive(database_path, matching_options=matching, verification_options=verification,
                                  device=pycolmap.Device.cpu)
    else:
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = int(options.sequential_overlap)
        pycolmap.match_sequential(database_path, matching_options=matching, pairing_options=pairing,
                                  verification_options=verification, device=pycolmap.Device.cpu)
        _match_loops(database_path, options, matching, verification)


def _size_groups(image_dir: Path, options: FeatureOptions):
    """The readable images by size: groups to extract (the calibrated one first), groups too small, unreadable files."""
    files = list_image_files(image_dir)
    sizes, unreadable, damaged = scan_images(files, workers=options.num_threads)
    warnings = damage_warnings(unreadable, damaged)
    readable = sum(len(v) for v in sizes.values())
    if readable < 3:
        raise NotEnoughViewsError(
            f"{image_dir} has {readable} readable image(s)" + (f" ({len(unreadable)} unreadable)" if unreadable else "")
            + "; self-calibration needs at least 3 views of the scene")
    groups, skipped = [], []
    for (w, h), names in sorted(sizes.items(), key=lambda kv: size_group_key(kv[0], len(kv[1]))):
        group = ImageGroup(w, h, tuple(names))
        if len(names) >= options.min_group_size:
            groups.append(group)
        else:
            skipped.append(group)
            warnings.append(f"skipped {len(names)} image(s) of size {w}x{h} ({', '.join(names[:3])}"
                            f"{', ...' if len(names) > 3 else ''}): a camera needs at least "
                            f"{options.min_group_size} images of one size")
    if not groups:
        raise NotEnoughViewsError(
            f"no image size in {image_dir} has {options.min_group_size} images (sizes: "
            + ", ".join(f"{w}x{h} x{len(n)}" for (w, h), n in sorted(sizes.items()))
            + "); one camera needs at least 3 views of one size")
    return groups, skipped, unreadable, warnings


def run_features(image_dir: str | Path, database_path: str | Path, options: FeatureOptions = FeatureOptions(), *,
                 rng: np.random.Generator, progress: Progress | None = None) -> FeatureResult:
    """Scan, group by size, extract SIFT and match into a new COLMAP database.

    Parameters
    ----------
    image_dir : folder of the images (read only; COLMAP image names are file names in it).
    database_path : the database to create (must not exist yet).
    options : see :class:`FeatureOptions`.
    rng : seeds COLMAP's RANSAC of the two-view verification.
    progress : ``progress(label, done, total)``.

    Raises
    ------
    InputError
        No image files, the database exists, unknown matcher.
    NotEnoughViewsError
        Fewer than 3 readable images, or no size group with ``min_group_size`` images.
    """
    image_dir, database_path = Path(image_dir), Path(database_path)
    if options.matcher not in MATCHERS:
        raise InputError(f"matcher {options.matcher!r} is not one of {', '.join(MATCHERS)}")
    if options.extractor not in EXTRACTORS:
        raise InputError(f"extractor {options.extractor!r} is not one of {', '.join(EXTRACTORS)}")
    if database_path.exists():
        raise InputError(f"{database_path} already exists; the feature stage writes a new database")
    t0 = time.perf_counter()
    groups, skipped, unreadable, warnings = _size_groups(image_dir, options)
    scan_seconds = time.perf_counter() - t0

    total = sum(len(g.names) for g in groups)
    t1 = time.perf_counter()
    database_path.parent.mkdir(parents=True, exist_ok=True)
    done = 0
    extracted = []
    with colmap_logging(options.colmap_log):
        for group in groups:
            group, done = _extract_group(database_path, image_dir, group, options, done, total, progress)
            extracted.append(group)
        number_images_by_name(database_path)  # COLMAP numbers them as its threads finish: not reproducible
        extraction_seconds = time.perf_counter() - t1
        keypoints, _, _ = _database_counts(database_path)
        missing = [n for g in extracted for n in g.names if n not in keypoints]
        warnings += [f"skipped {name}: COLMAP could not read it" for name in missing]
        empty = [n for n, k in keypoints.items() if k == 0]
        warnings += [f"{name} has no SIFT features (a blank or featureless image)" for name in empty]
        num_images = len(keypoints)
        if num_images < 3:
            raise NotEnoughViewsError(f"only {num_images} image(s) of {image_dir} could be read by COLMAP; "
                                      "self-calibration needs at least 3")
        matcher = options.matcher
        if matcher == "auto":
            matcher = "fast" if num_images <= options.exhaustive_max_images else "retrieval"
        if matcher in FAST_MATCHERS and not faiss_available():
            if options.matcher != "auto":
                raise InputError(f"--matcher {matcher} needs faiss, which is not installed: pip install faiss-cpu")
            matcher = "exhaustive" if num_images <= options.exhaustive_max_images else "sequential"
            warnings.append(f"faiss is not installed (pip install faiss-cpu): matched with pycolmap's {matcher} "
                            "matcher instead")
        t2 = time.perf_counter()
        fast = None
        if matcher in FAST_MATCHERS:
            fast = match_fast(database_path, matcher, num_threads=int(options.num_threads), rng=rng, progress=progress)
        else:
            if progress:
                progress(f"matching ({matcher})", 0, 1)
            _match(database_path, matcher, options, rng)
            if progress:
                progress(f"matching ({matcher})", 1, 1)
        matching_seconds = time.perf_counter() - t2
    keypoints, matched, verified = _database_counts(database_path)
    return FeatureResult(
        database_path=database_path, groups=tuple(extracted), skipped_groups=tuple(skipped),
        unreadable=tuple(unreadable), matcher=matcher, extractor=options.extractor, num_images=num_images,
        num_keypoints=int(sum(keypoints.values())), keypoints_per_image=keypoints, num_pairs_matched=matched,
        num_verified_pairs=verified, scan_seconds=scan_seconds, extraction_seconds=extraction_seconds,
        matching_seconds=matching_seconds, warnings=tuple(warnings), fast_matching=fast,
    )
