"""The one place that allocates GTSAM keys (DESIGN.md section 5).

A key is a 64-bit integer: 8 bits of tag ('x' robot pose, 'l' landmark), 24 bits of robot index,
32 bits of node index. Robots and landmarks get compact indices in order of first appearance.
`describe(key)` prints `x3@robot2` / `l@L7`.
"""

from __future__ import annotations

_POSE_TAG = ord("x")
_LANDMARK_TAG = ord("l")
_NODE_BITS = 32
_ROBOT_BITS = 24


class KeyRegistry:
    def __init__(self) -> None:
        self._robots: dict[str, int] = {}
        self._landmarks: dict[str, int] = {}
        self._robot_names: list[str] = []
        self._landmark_names: list[str] = []

    def robot_index(self, robot: str) -> int:
        idx = self._robots.get(robot)
        if idx is None:
            idx = len(self._robot_names)
            if idx >= 1 << _ROBOT_BITS:
                raise OverflowError("too many robots for the key layout")
            self._robots[robot] = idx
            self._robot_names.append(robot)
        return idx

    def pose(self, robot: str, node: int) -> int:
        """Key of node number `node` (0, 1, ...) of `robot`."""
        if not 0 <= node < 1 << _NODE_BITS:
            raise OverflowError(f"node index {node} out of range")
        return (_POSE_TAG << 56) | (self.robot_index(robot) << _NODE_BITS) | node

    def landmark(self, landmark: str) -> int:
        idx = self._landmarks.get(landmark)
        if idx is None:
            idx = len(self._landmark_names)
            self._landmarks[landmark] = idx
            self._landmark_names.append(landmark)
        return (_LANDMARK_TAG << 56) | idx

    @staticmethod
    def is_landmark(key: int) -> bool:
        return key >> 56 == _LANDMARK_TAG

    def robot_of(self, key: int) -> str | None:
        """The robot a pose key belongs to (None for a landmark key)."""
        if key >> 56 != _POSE_TAG:
            return None
        return self._robot_names[(key >> _NODE_BITS) & ((1 << _ROBOT_BITS) - 1)]

    def describe(self, key: int) -> str:
        tag = key >> 56
        if tag == _POSE_TAG:
            robot = self._robot_names[(key >> _NODE_BITS) & ((1 << _ROBOT_BITS) - 1)]
            return f"x{key & ((1 << _NODE_BITS) - 1)}@{robot}"
        if tag == _LANDMARK_TAG:
            return f"l@{self._landmark_names[key & ((1 << 56) - 1)]}"
        return f"?{key}"
