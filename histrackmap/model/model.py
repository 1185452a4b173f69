"""`HisTrackMap`: the per-frame network with its track state (docs/model.md, paper Sec. 3).

One frame (`forward` = `run_frame` + `select` + `next_state`):

1. **Propagate the state** into this frame with the ego motion `local_t_SE3_local_prev`: history
   maps warped (`M_w`), track reference points moved explicitly by the relative pose (no Motion
   MLP), previous `F_bev` warped (BEV memory). Valid pixels `M_w > tau_map`.
2. **Encode**: images -> `F_pv` (ResNet + FPN) -> `F_bev` (spatial cross-attention, memory fused).
3. **Prior fusion** initialises the track queries (class embedding, PV and BEV priors).
4. **Decode** `[N_q detection; T track]` queries -> points, class logits, scores (every layer).
5. **Select**: detection queries with `S >= tau_det` are newborn, track queries with
   `S >= tau_track` continue; the others are discarded (training passes the selection that the
   assignment to GT gives instead). A query within `duplicate_m` chamfer distance of a kept query
   of its class that comes first (continued tracks, then newborns, by score: `suppression`) is
   suppressed: a re-detection is not born, the weaker of two converging tracks ends, and its output
   score (`FrameOutput.output_scores`) is scaled down so that mAP ranks it below the kept ones. A
   newborn within `inherit_m` of where a track that ends this frame was continues that track's id
   (`Selection.inherit`): a re-detected element keeps its track.
6. **Next state**: kept tracks (in order) then newborns; a track keeps its (decoded) query
   embedding, its points become the next frame's reference points, its history map is
   `max(lambda M_w, Raster(P) S)` (newborn: `Raster(P) S`); newborns get fresh track ids.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor, nn

from histrackmap.model import history, suppression
from histrackmap.model.backbone import ImageBackbone
from histrackmap.model.bev_encoder import BevEncoder, BevSegHead
from histrackmap.model.config import ModelConfig
from histrackmap.model.decoder import DecoderOutput, MapDecoder
from histrackmap.model.denoising import DenoisingQueries
from histrackmap.model.geometry import denormalize_points, resample_inside, transform_normalized_points, warp_bev
from histrackmap.model.prior_fusion import PriorFusion


@dataclass(frozen=True)
class EncodedFrame:
    """A frame's encoder output computed beforehand (a frozen encoder's cache, or an oracle BEV):
    `pv0` (N_cam, C_fpn, h, w) the first FPN level (the PV prior reads it), `bev` (C_bev, H, W) F_bev."""

    pv0: Tensor
    bev: Tensor

    def to(self, device: torch.device | str | None) -> "EncodedFrame":
        return self if device is None else EncodedFrame(self.pv0.to(device), self.bev.to(device))


@dataclass(frozen=True)
class FrameInputs:
    """What the network sees of one frame (`features`: its encoder output, when computed beforehand)."""

    images: Tensor  # (N_cam, 3, H, W) normalised, at the config's image size
    image_SE3_local: Tensor  # (N_cam, 4, 4) float32: local frame -> resized-image pixels
    local_t_SE3_local_prev: NDArray[np.float64]  # (4, 4) previous local frame -> this one (identity at start)
    history_SE3: NDArray[np.float64] | None = None  # motion that warps the history maps (pose-noise studies)
    track_SE3: NDArray[np.float64] | None = None  # motion that moves the track reference points (training noise)
    features: EncodedFrame | None = None  # given: `encode` returns it instead of running the encoder
    denoise: DenoisingQueries | None = None  # training: noised GT copies decoded beside the queries (`denoising`)

    @property
    def history_motion(self) -> NDArray[np.float64]:
        return self.local_t_SE3_local_prev if self.history_SE3 is None else self.history_SE3

    @property
    def track_motion(self) -> NDArray[np.float64]:
        return self.local_t_SE3_local_prev if self.track_SE3 is None else self.track_SE3


@dataclass(frozen=True)
class TrackState:
    """The tracks carried from one frame to the next, all in the previous frame's local coordinates."""

    track_ids: NDArray[np.int64]  # (T,)
    class_ids: Tensor  # (T,) long
    queries: Tensor  # (T, C)
    points: Tensor  # (T, N_p, 2) ROI-normalised, detached
    history: NDArray[np.float32]  # (T, H, W)
    bev: Tensor | None  # (C_bev, H, W) previous F_bev (detached), None at the start
    next_id: int = 0
    gt_track_ids: NDArray[np.int64] | None = None  # (T,) training: the GT instance each track follows

    def __len__(self) -> int:
        return len(self.track_ids)

    @classmethod
    def empty(cls, config: ModelConfig, device: torch.device | None = None) -> "TrackState":
        return cls(track_ids=np.zeros(0, dtype=np.int64), class_ids=torch.zeros(0, dtype=torch.long, device=device),
                   queries=torch.zeros(0, config.decoder_channels, device=device),
                   points=torch.zeros(0, config.num_points, 2, device=device),
                   history=history.empty_maps(config.grid), bev=None, next_id=0,
                   gt_track_ids=np.zeros(0, dtype=np.int64))

    def with_memory(self, bev: Tensor) -> "TrackState":
        """This state with `bev` (this frame's F_bev, detached) as the next frame's BEV memory and the
        tracks unchanged: the state after an encoder-only frame (BEV pre-training, a frozen encoder's
        cache), as `HisTrackMap.next_state` stores the memory after a full one."""
        return dataclasses.replace(self, bev=bev.detach())


@dataclass(frozen=True)
class FrameOutput:
    decoder: DecoderOutput  # all queries, detection first
    num_detection: int
    bev: Tensor  # (C_bev, H, W) F_bev of this frame
    seg_logits: Tensor | None  # (3, 2H, 2W)
    warped_history: NDArray[np.float32]  # (T, H, W) M_w of the incoming tracks
    valid: NDArray[np.bool_]  # (T, H, W) M_w > tau_map
    state: TrackState  # the incoming state
    references: Tensor | None = None  # (T, N_p, 2) the tracks' reference points: last frame's, moved into this one
    suppressed: NDArray[np.bool_] | None = None  # (N_q + T,) duplicates of kept queries (set by `forward`)

    @property
    def scores(self) -> Tensor:
        return self.decoder.scores

    @property
    def output_scores(self) -> NDArray[np.float32]:
        """The scores the predictor writes: the decoded ones, a suppressed duplicate's scaled down."""
        scores = self.scores.detach().cpu().numpy()
        if self.suppressed is None:
            return scores.astype(np.float32)
        return suppression.rescored(scores, self.suppressed)


@dataclass(frozen=True)
class Selection:
    """Which queries survive: `keep_detection` (N_q,) newborns, `keep_track` (T,) continued tracks."""

    keep_detection: NDArray[np.bool_]
    keep_track: NDArray[np.bool_]
    suppressed: NDArray[np.bool_] | None = None  # (N_q + T,) queries that repeat a kept one (`suppression`)
    inherit: NDArray[np.int64] | None = None  # (N_q,) the track row an ended track's newborn continues, -1 none


class HisTrackMap(nn.Module):
    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.backbone = ImageBackbone(config)
        self.bev_encoder = BevEncoder(config)
        self.seg_head = BevSegHead(config)
        self.prior_fusion = PriorFusion(config)
        self.decoder = MapDecoder(config)

    def set_prior_fusion(self, *, use_class_embedding: bool, use_pv_prior: bool, use_bev_prior: bool) -> None:
        """Switch the prior-fusion parts (training stage 2: all; stage 3: BEV prior only). The weights of
        every part exist either way; the checkpoint records the switches in its config."""
        config = dataclasses.replace(self.config, use_class_embedding=use_class_embedding,
                                     use_pv_prior=use_pv_prior, use_bev_prior=use_bev_prior)
        for module in self.modules():
            if isinstance(getattr(module, "config", None), ModelConfig):
                module.config = config

    @property
    def image_hw(self) -> tuple[int, int]:
        return (self.config.image_height, self.config.image_width)

    # ---- one frame -------------------------------------------------------------------------
    def encode(self, inputs: FrameInputs, state: TrackState, *, backbone_grad: bool = True) -> tuple[list[Tensor], Tensor]:
        """Step 2 with the BEV memory of step 1: `(F_pv levels, F_bev)`.

        `backbone_grad` False runs the image backbone without autograd (MapTracker trains it on the
        clip's last frame only); the BEV encoder still gets gradients. Inputs that carry their
        `features` (a frozen encoder's cache, an oracle BEV) are returned as they are.
        """
        if inputs.features is not None:
            return [inputs.features.pv0], inputs.features.bev
        expected = (3, *self.image_hw)
        if inputs.images.ndim != 4 or tuple(inputs.images.shape[1:]) != expected:
            raise ValueError(f"HisTrackMap: images must be (N_cam, {expected}), got {tuple(inputs.images.shape)}")
        memory = memory_valid = None
        if state.bev is not None and self.config.use_bev_memory:
            motion = np.asarray(inputs.local_t_SE3_local_prev, dtype=np.float64)
            memory, memory_valid = warp_bev(state.bev, motion, self.config.roi)
        with torch.set_grad_enabled(backbone_grad and torch.is_grad_enabled()):
            pv = self.backbone(inputs.images)
        bev = self.bev_encoder(pv, inputs.image_SE3_local, self.image_hw, memory, memory_valid)
        return pv, bev

    def run_frame(self, inputs: FrameInputs, state: TrackState, *, with_seg: bool | None = None,
                  backbone_grad: bool = True) -> FrameOutput:
        """Steps 1-4: propagate the state, encode, fuse priors, decode (`backbone_grad`: see `encode`)."""
        config = self.config
        warped = history.warp_history(config.grid, state.history, inputs.history_motion)
        valid = history.valid_pixels(warped, config.tau_map)
        # a point that left the ROI is clamped to its edge (a margin inside: at the edge itself the inverse
        # sigmoid is +-9.2 and the refinement's gradient ~1e-4, so the point could never come back)
        margin = config.track_reference_margin
        moved = transform_normalized_points(state.points, inputs.track_motion, config.roi)
        references = resample_inside(moved, margin) if config.track_reference_resample else moved.clamp(margin, 1.0 - margin)
        pv, bev = self.encode(inputs, state, backbone_grad=backbone_grad)
        device = bev.device
        track_queries = self.prior_fusion(state.queries, state.class_ids, torch.as_tensor(valid, device=device),
                                          bev, pv[0], inputs.image_SE3_local, self.image_hw)
        decoded = self.decoder(bev, track_queries, references, with_aux=self.training,
                               denoise=inputs.denoise if self.training else None)
        want_seg = self.training if with_seg is None else with_seg
        seg = self.seg_head(bev).float() if want_seg else None
        # outputs are float32 under autocast too: losses, matching and the track state stay in fp32
        return FrameOutput(decoder=decoded.float(), num_detection=config.num_queries, bev=bev.float(), seg_logits=seg,
                           warped_history=warped, valid=valid, state=state, references=references.detach())

    def select(self, output: FrameOutput) -> Selection:
        """Step 5 by the paper's thresholds, duplicates of kept queries suppressed (`duplicate_m`)."""
        scores = output.scores.detach().cpu().numpy()
        count = output.num_detection
        keep_detection = scores[:count] >= self.config.tau_det
        keep_track = scores[count:] >= self.config.tau_track
        if self.config.duplicate_m <= 0:
            return Selection(keep_detection=keep_detection, keep_track=keep_track)
        last = output.decoder
        metres = denormalize_points(last.points[-1].detach(), self.config.roi)
        classes = last.logits[-1].detach().argmax(dim=-1).cpu().numpy()
        order = suppression.priority_order(scores, count, keep_detection, keep_track)
        suppressed = suppression.duplicates(metres, classes, order, self.config.duplicate_m)
        keep_detection &= ~suppressed[:count]
        keep_track &= ~suppressed[count:]
        newborn = np.flatnonzero(keep_detection)
        ended = count + np.flatnonzero(~keep_track)
        inherit = np.full(count, -1, dtype=np.int64)
        if output.references is not None:  # where an ended track was, moved into this frame (its decoded points
            # are trained towards "no object" once it ends: they need not be near its element)
            metres = metres.clone()
            metres[count:] = denormalize_points(output.references.to(metres.device), self.config.roi)
            classes = classes.copy()
            classes[count:] = output.state.class_ids.cpu().numpy()
        continued = suppression.inherited_tracks(metres, classes, scores, newborn, ended, self.config.inherit_m)
        inherit[newborn] = np.where(continued >= 0, continued - count, -1)
        return Selection(keep_detection=keep_detection, keep_track=keep_track, suppressed=suppressed, inherit=inherit)

    def next_state(self, output: FrameOutput, selection: Selection, *, keep_graph: bool = False,
                   gt_track_ids: NDArray[np.int64] | None = None) -> tuple[TrackState, NDArray[np.int64]]:
        """Step 6. Returns the new state and, per new track, the index of its query in `output`.

        `keep_graph`: keep the track query embeddings attached to the graph (MapTracker detaches them
        between frames, and so does training here by default).
        `gt_track_ids` (training): per new track (kept tracks in order, then newborns) the GT track id it
        follows next frame, -1 for a false-positive track (trained towards "no object").
        """
        config = self.config
        state = output.state
        count = output.num_detection
        keep_track = np.asarray(selection.keep_track, dtype=bool)
        newborn = np.flatnonzero(np.asarray(selection.keep_detection, dtype=bool))
        kept_rows = np.flatnonzero(keep_track)
        chosen = np.concatenate([count + kept_rows, newborn]).astype(np.int64)
        decoded = output.decoder
        points = decoded.points[-1].detach()
        classes = decoded.logits[-1].detach().argmax(dim=-1)
        scores = decoded.scores.detach().cpu().numpy().astype(np.float32)
        metres = denormalize_points(points, config.roi).cpu().numpy().astype(np.float64)
        class_np = classes.cpu().numpy()
        track_index = count + np.arange(len(state))
        track_rasters = history.rasterize_instances(config.grid, metres[track_index], class_np[track_index],
                                                    thickness_px=config.history_thickness_px)
        newborn_rasters = history.rasterize_instances(config.grid, metres[newborn], class_np[newborn],
                                                      thickness_px=config.history_thickness_px)
        maps = history.update_history(output.warped_history, keep_track, track_rasters, scores[track_index],
                                      newborn_rasters, scores[newborn], config.decay_lambda)
        index = torch.as_tensor(chosen, device=points.device)
        queries = decoded.queries[index]
        if not keep_graph:
            queries = queries.detach()
        inherit = (np.full(len(newborn), -1, dtype=np.int64) if selection.inherit is None
                   else np.asarray(selection.inherit, dtype=np.int64)[newborn])
        fresh = inherit < 0
        new_ids = np.empty(len(newborn), dtype=np.int64)
        new_ids[fresh] = np.arange(state.next_id, state.next_id + int(fresh.sum()), dtype=np.int64)
        new_ids[~fresh] = state.track_ids[inherit[~fresh]]
        gt_ids = None
        if gt_track_ids is not None:
            gt_ids = np.asarray(gt_track_ids, dtype=np.int64).reshape(-1)
            if len(gt_ids) != len(chosen):
                raise ValueError(f"next_state: {len(gt_ids)} GT track ids for {len(chosen)} new tracks")
        new_state = TrackState(
            track_ids=np.concatenate([state.track_ids[kept_rows], new_ids]),
            class_ids=classes[index], queries=queries, points=points[index], history=maps,
            bev=output.bev.detach(), next_id=state.next_id + int(fresh.sum()), gt_track_ids=gt_ids)
        return new_state, chosen

    def forward(self, inputs: FrameInputs, state: TrackState) -> tuple[FrameOutput, TrackState, NDArray[np.int64]]:
        """Inference step: `(output, new state, query index of each new track)`."""
        output = self.run_frame(inputs, state)
        selection = self.select(output)
        new_state, chosen = self.next_state(output, selection)
        return dataclasses.replace(output, suppressed=selection.suppressed), new_state, chosen
