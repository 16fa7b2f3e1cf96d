"""Segmenters: a keyframe image + the class prompts -> per-class scores (paper Sec. III-A, step 3).

A class's score at a pixel is the maximum, over its prompt's detections, of detection score times
mask probability; a pixel inside no detection's mask scores 0 for that class, and a pixel that no
prompt explains (all five scores 0) later gets the ignore id. Sky is not prompted: the height
prior assigns it from the monocular depth, after the segmenter has seen the full image.

Two implementations share the `Segmenter` protocol:

- `PrecomputedSegmenter` reads the scores stored with the sequence (`segmenter/<stamp>.npz`,
  written by the simulator or by an offline SAM 3 run);
- `Sam3Segmenter` runs SAM 3 through Hugging Face transformers (`Sam3Model` / `Sam3Processor`)
  from a local copy of the gated `facebook/sam3` weights, only ever with
  `local_files_only=True`: absent weights or an absent transformers give an error saying what to
  install or where to put the weights, never a download. The image features are computed once
  per keyframe and reused for the five prompts.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping, Protocol, Sequence

import numpy as np

from ..classes import PROMPTED_CLASSES, PROMPTS
from ..data.formats import DatasetError
from ..data.reader import CameraFrame

NUM_PROMPTED = len(PROMPTED_CLASSES)
SAM3_DIR_ENV = "ARBORSPLAT_SAM3_DIR"
SAM3_MODEL_ID = "facebook/sam3"


class SegmenterUnavailable(RuntimeError):
    """The requested segmenter cannot run here (missing package or weights); the message says why."""


class Segmenter(Protocol):
    """Anything that scores the prompted classes of a keyframe image."""

    def scores(self, frame_or_image: CameraFrame | np.ndarray,
               prompts: Mapping[int, str] = PROMPTS) -> np.ndarray:
        """-> (5, h, w) float32 scores in [0, 1] of classes 1-5 (ground, canopy, trunk, trellis,
        fruit), 0 where the class's prompt explains nothing; (h, w) has the image's aspect."""
        ...


def _check_prompts(prompts: Mapping[int, str]) -> None:
    if tuple(sorted(prompts)) != PROMPTED_CLASSES:
        raise ValueError(f"prompts must cover exactly the classes {PROMPTED_CLASSES} "
                         f"(one text per class), got {sorted(prompts)}")


# --------------------------------------------------------------------------------------------
# Score composition (shared by every detector-style segmenter)
# --------------------------------------------------------------------------------------------
def detection_scores(pred_logits: np.ndarray, presence_logit: float | np.ndarray | None) -> np.ndarray:
    """SAM 3's per-query detection score: sigmoid(pred_logits) * sigmoid(presence_logit)."""
    s = 1.0 / (1.0 + np.exp(-np.asarray(pred_logits, np.float64)))
    if presence_logit is not None:
        s = s / (1.0 + np.exp(-np.asarray(presence_logit, np.float64)))
    return s.astype(np.float32)


def class_score_map(det_scores: np.ndarray, mask_probs: np.ndarray, mask_threshold: float = 0.5,
                    shape: tuple[int, int] | None = None) -> np.ndarray:
    """One class's score map from its prompt's detections.

    det_scores (N,) detection scores, mask_probs (N, h, w) mask probabilities in [0, 1]. A pixel
    belongs to a detection where its mask probability reaches `mask_threshold` (SAM 3's own
    binarization); its score there is det_score * mask_prob, and the class's score is the
    maximum over detections (0 where no detection covers the pixel). With no detection (N = 0)
    `shape` gives the (h, w) of the all-zero map."""
    det_scores = np.asarray(det_scores, np.float32).reshape(-1)
    mask_probs = np.asarray(mask_probs, np.float32)
    if len(det_scores) == 0:
        if shape is None and mask_probs.ndim == 3:
            shape = mask_probs.shape[1:]
        if shape is None:
            raise ValueError("no detections and no shape: cannot size the score map")
        return np.zeros(shape, np.float32)
    if mask_probs.ndim != 3 or mask_probs.shape[0] != len(det_scores):
        raise ValueError(f"mask_probs must be (N, h, w) with N = {len(det_scores)}, got {mask_probs.shape}")
    weighted = np.where(mask_probs >= mask_threshold, mask_probs, 0.0) * det_scores[:, None, None]
    return weighted.max(axis=0).astype(np.float32)


def compose_scores(detections: Mapping[int, tuple[np.ndarray, np.ndarray]], shape: tuple[int, int],
                   mask_threshold: float = 0.5) -> np.ndarray:
    """{class id: (det_scores (N,), mask_probs (N, h, w))} for classes 1-5 -> (5, h, w) float32."""
    missing = [c for c in PROMPTED_CLASSES if c not in detections]
    if missing:
        raise ValueError(f"detections missing for classes {missing}")
    out = np.zeros((NUM_PROMPTED, *shape), np.float32)
    for k, c in enumerate(PROMPTED_CLASSES):
        det, probs = detections[c]
        out[k] = class_score_map(det, probs, mask_threshold, shape)
    return out


# --------------------------------------------------------------------------------------------
# Precomputed scores
# --------------------------------------------------------------------------------------------
class PrecomputedSegmenter:
    """Scores stored with the sequence (`zed_multi/<cam>/segmenter/<stamp>.npz`).

    The file holds the five class maps in id order and no prompt texts, so only the prompted
    class ids are checked against `prompts`."""

    def scores(self, frame_or_image: CameraFrame | np.ndarray,
               prompts: Mapping[int, str] = PROMPTS) -> np.ndarray:
        _check_prompts(prompts)
        if not isinstance(frame_or_image, CameraFrame):
            raise TypeError("precomputed scores belong to a sequence frame: pass the CameraFrame, "
                            f"not a {type(frame_or_image).__name__}")
        frame = frame_or_image
        scores = frame.segmenter_scores
        if scores is None:
            rgb = frame.paths["rgb"]
            expected = rgb.parent.parent / "segmenter" / f"{rgb.stem}.npz"
            raise DatasetError(expected, "precomputed segmenter scores of this frame are missing; "
                               "run a live segmenter instead (--segmenter sam3)")
        return scores


# --------------------------------------------------------------------------------------------
# SAM 3 through transformers
# --------------------------------------------------------------------------------------------
_WEIGHT_PATTERNS = ("*.safetensors", "pytorch_model*.bin")


def find_sam3_weights(model_dir: os.PathLike | str | None) -> Path:
    """Check that `model_dir` (or $ARBORSPLAT_SAM3_DIR) holds a local SAM 3 checkpoint; returns it.

    Raises SegmenterUnavailable explaining where the weights go; never downloads anything."""
    if model_dir is None:
        model_dir = os.environ.get(SAM3_DIR_ENV)
    how = (f"SAM 3 weights ({SAM3_MODEL_ID}, gated on the Hugging Face Hub) are needed locally: "
           f"on a machine with access run `hf download {SAM3_MODEL_ID} --local-dir DIR`, copy DIR "
           f"here and pass it (--sam3-dir DIR, or set {SAM3_DIR_ENV}=DIR). Nothing is downloaded "
           f"by this program. Sequences with precomputed scores need no weights "
           f"(--segmenter precomputed).")
    if model_dir is None:
        raise SegmenterUnavailable(f"no SAM 3 weight folder given. {how}")
    path = Path(model_dir)
    if not path.is_dir():
        raise SegmenterUnavailable(f"SAM 3 weight folder {path} does not exist. {how}")
    problems = []
    if not (path / "config.json").is_file():
        problems.append("config.json")
    if not any(any(path.glob(p)) for p in _WEIGHT_PATTERNS):
        problems.append("model weights (*.safetensors)")
    if not (path / "preprocessor_config.json").is_file() and not (path / "processor_config.json").is_file():
        problems.append("processor config (preprocessor_config.json)")
    if problems:
        raise SegmenterUnavailable(f"SAM 3 weight folder {path} lacks {', '.join(problems)}. {how}")
    return path


def _import_sam3_classes():
    try:
        import transformers
    except ImportError:
        raise SegmenterUnavailable(
            "the SAM 3 segmenter needs Hugging Face transformers >= 5 (Sam3Model, Sam3Processor): "
            "pip install 'transformers>=5'") from None
    try:
        return transformers.Sam3Model, transformers.Sam3Processor
    except AttributeError:
        raise SegmenterUnavailable(
            f"transformers {transformers.__version__} has no Sam3Model/Sam3Processor: "
            "pip install -U 'transformers>=5'") from None


class Sam3Segmenter:
    """SAM 3 (promptable concept segmentation) from a local checkpoint, one text prompt per class.

    Per keyframe the vision backbone runs once (`get_vision_features`); each prompt then runs the
    text encoder, the DETR-style decoder and the mask head on those features. Detections are the
    queries whose score sigmoid(pred_logits) * sigmoid(presence_logits) exceeds `score_threshold`
    (SAM 3's default 0.3); their mask probabilities, upsampled bilinearly to the output size,
    combine by `class_score_map`. The paper selects the top class without thresholding the
    scores; the detection and mask thresholds only decide which pixels a prompt explains.

    output_size: (w, h) of the returned maps; default the input image's size."""

    def __init__(self, model_dir: os.PathLike | str | None = None, device: str = "cpu",
                 score_threshold: float = 0.3, mask_threshold: float = 0.5,
                 output_size: tuple[int, int] | None = None):
        path = find_sam3_weights(model_dir)
        model_cls, processor_cls = _import_sam3_classes()
        import torch

        self._torch = torch
        self.device = device
        self.score_threshold = score_threshold
        self.mask_threshold = mask_threshold
        self.output_size = output_size
        self.processor = processor_cls.from_pretrained(str(path), local_files_only=True)
        self.model = model_cls.from_pretrained(str(path), local_files_only=True).to(device).eval()

    def scores(self, frame_or_image: CameraFrame | np.ndarray,
               prompts: Mapping[int, str] = PROMPTS) -> np.ndarray:
        _check_prompts(prompts)
        rgb = frame_or_image.rgb if isinstance(frame_or_image, CameraFrame) else np.asarray(frame_or_image)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"expected an (H, W, 3) uint8 RGB image, got {rgb.dtype} {rgb.shape}")
        torch = self._torch
        w, h = self.output_size or (rgb.shape[1], rgb.shape[0])
        detections: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        with torch.inference_mode():
            image_inputs = self.processor(images=rgb, return_tensors="pt").to(self.device)
            vision = self.model.get_vision_features(pixel_values=image_inputs.pixel_values)
            for c in PROMPTED_CLASSES:
                text_inputs = self.processor(text=prompts[c], return_tensors="pt").to(self.device)
                out = self.model(vision_embeds=vision, **text_inputs)
                detections[c] = self._detections(out, (h, w))
        return compose_scores(detections, (h, w), self.mask_threshold)

    def _detections(self, out, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        torch = self._torch
        presence = getattr(out, "presence_logits", None)
        score = detection_scores(out.pred_logits[0].float().cpu().numpy(),
                                 None if presence is None else presence[0].float().cpu().numpy())
        keep = np.nonzero(score > self.score_threshold)[0]
        if len(keep) == 0:
            return np.zeros(0, np.float32), np.zeros((0, *shape), np.float32)
        logits = out.pred_masks[0][torch.from_numpy(keep).to(out.pred_masks.device)].float()
        probs = torch.nn.functional.interpolate(logits.sigmoid()[None], size=shape, mode="bilinear",
                                                align_corners=False)[0]
        return score[keep], probs.cpu().numpy()


# --------------------------------------------------------------------------------------------
# Factory
# --------------------------------------------------------------------------------------------
SEGMENTER_KINDS: Sequence[str] = ("precomputed", "sam3")


def make_segmenter(kind: str = "precomputed", **kwargs) -> Segmenter:
    """"precomputed" -> PrecomputedSegmenter(); "sam3" -> Sam3Segmenter(**kwargs)
    (model_dir, device, score_threshold, mask_threshold, output_size)."""
    if kind == "precomputed":
        if kwargs:
            raise TypeError(f"the precomputed segmenter takes no options, got {sorted(kwargs)}")
        return PrecomputedSegmenter()
    if kind == "sam3":
        return Sam3Segmenter(**kwargs)
    raise ValueError(f"unknown segmenter {kind!r}; choose one of {', '.join(SEGMENTER_KINDS)}")
