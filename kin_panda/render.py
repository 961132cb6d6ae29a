"""A picture of the arm: link origins from Pinocchio joined by lines, the goal, the goal box.

Kept apart from the dynamics (Gymnasium's envs mix them; we do not): the env hands this module
positions, and it hands back an RGB array. matplotlib is imported only here, through its
object API and the Agg canvas: no pyplot, so importing this leaves the caller's backend alone (a
notebook's inline figures went blank once a module had switched the backend to Agg).
"""

from __future__ import annotations

import itertools

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from kin_panda.robot import GOAL_HIGH_M, GOAL_LOW_M


class ArmRenderer:
    """Draws one frame per call into a reused figure; ``draw`` returns (H, W, 3) uint8."""

    def __init__(self, size_px: int = 400, elevation_deg: float = 20.0, azimuth_deg: float = -60.0):
        dpi = 100
        self.figure = Figure(figsize=(size_px / dpi, size_px / dpi), dpi=dpi)
        FigureCanvasAgg(self.figure)  # renders off screen, whatever backend pyplot uses
        self.axes = self.figure.add_subplot(projection="3d")
        self.axes.view_init(elev=elevation_deg, azim=azimuth_deg)
        self.axes.set_xlim(-0.8, 0.4)
        self.axes.set_ylim(-0.6, 0.6)
        self.axes.set_zlim(0.0, 1.2)
        self.axes.set_box_aspect((1.2, 1.2, 1.2))
        self.axes.set_xlabel("x (m)")
        self.axes.set_ylabel("y (m)")
        self.axes.set_zlabel("z (m)")
        for start, end in _box_edges(GOAL_LOW_M, GOAL_HIGH_M):
            self.axes.plot(*np.stack([start, end]).T, color="0.7", linewidth=0.8)
        (self._arm,) = self.axes.plot([], [], [], "-o", color="tab:blue", linewidth=4, markersize=4)
        (self._tool,) = self.axes.plot([], [], [], "o", color="tab:orange", markersize=7)
        (self._goal,) = self.axes.plot([], [], [], "*", color="tab:red", markersize=14)
        (self._path,) = self.axes.plot([], [], [], "-", color="tab:orange", linewidth=1.5)
        self._title = self.axes.set_title("", fontsize=9)

    def draw(
        self,
        link_positions: np.ndarray,
        goal: np.ndarray,
        path: np.ndarray | None = None,
        title: str = "",
    ) -> np.ndarray:
        """Render links (K, 3) and goal (3,), world frame metres, to an RGB image; ``path``
        (T, 3): the tool's positions so far, drawn as a line; ``title`` above the axes."""
        trail = np.zeros((0, 3)) if path is None else np.asarray(path).reshape(-1, 3)
        self._path.set_data_3d(*trail.T)
        self._title.set_text(title)
        self._arm.set_data_3d(*link_positions.T)
        self._tool.set_data_3d(*link_positions[-1:].T)
        self._goal.set_data_3d([goal[0]], [goal[1]], [goal[2]])
        self.figure.canvas.draw()
        return np.asarray(self.figure.canvas.buffer_rgba())[..., :3].copy()

    def close(self) -> None:
        self.figure.clear()  # no pyplot figure manager holds it: clearing frees the artists


def _box_edges(low: np.ndarray, high: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """The 12 edges of an axis-aligned box as (start, end) pairs."""
    corners = [np.array(c) for c in itertools.product(*zip(low, high, strict=True))]
    return [(a, b) for a, b in itertools.combinations(corners, 2) if np.count_nonzero(a != b) == 1]
