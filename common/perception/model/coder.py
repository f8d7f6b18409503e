"""NMS-free decoding (BEVFormer's ``NMSFreeCoder``) and the conversion to ego-frame Detections.

Top-``max_num`` sigmoid scores over all (query, class) pairs, boxes decoded from BEVFormer's code
(centre in the LiDAR frame, log sizes w/l/h, sin/cos of the yaw, velocity), kept if the centre
lies inside ``post_center_range``. BEVFormer's yaw follows mmdet3d 0.x's LiDAR box convention,
``yaw_mmdet3d = -heading - pi/2`` (its nuScenes converter writes ``-rot - pi/2``), so the heading of
the length axis in the LiDAR frame is ``-yaw - pi/2``; centres, headings and velocities are then
moved into the ego frame with the frame's ``lidar2ego``.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from common.perception.detections import Detections


def decode(cls_logits: torch.Tensor, boxes: torch.Tensor, cfg, lidar2ego: list[np.ndarray]):
    """cls_logits (B, Q, K), boxes (B, Q, 10) -> one Detections per sample (on the CPU: the
    top-k selection is done where the logits are, then the selected boxes are copied once)."""
    b, q, k = cls_logits.shape
    n = min(cfg.max_num, q * k)
    scores, idx = cls_logits.float().sigmoid().reshape(b, -1).topk(n, dim=-1)
    labels = idx % k
    sel = torch.gather(boxes.float(), 1, (idx // k)[..., None].expand(b, n, boxes.shape[-1]))
    scores, labels, sel = scores.cpu(), labels.cpu(), sel.cpu()  # to numpy below
    centre = sel[..., [0, 1, 4]]
    size = sel[..., [2, 3, 5]].exp()
    yaw_mm = torch.atan2(sel[..., 6], sel[..., 7])
    vel = sel[..., 8:10]
    pcr = torch.tensor(cfg.post_center_range, dtype=centre.dtype, device=centre.device)
    keep = ((centre >= pcr[:3]) & (centre <= pcr[3:])).all(-1)
    out = []
    for i in range(b):
        m = keep[i].numpy()
        c = centre[i].double().numpy()[m]
        t = np.asarray(lidar2ego[i], dtype=np.float64)
        rot, trans = t[:3, :3], t[:3, 3]
        heading = -yaw_mm[i].double().numpy()[m] - math.pi / 2 + math.atan2(rot[1, 0], rot[0, 0])
        heading = (heading + math.pi) % (2 * math.pi) - math.pi
        out.append(
            Detections(
                centers=c @ rot.T + trans,
                sizes=size[i].double().numpy()[m],
                yaw=heading,
                velocity=vel[i].double().numpy()[m] @ rot[:2, :2].T,
                scores=scores[i].double().numpy()[m],
                labels=labels[i].numpy()[m].astype(np.int64),
            )
        )
    return out
