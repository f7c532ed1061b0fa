"""The one place that allocates GTSAM keys (docs/architecture.md §5; the key layout: §4).

A key is a 64-bit integer: 8 bits of tag ('x' robot pose, 'l' landmark), 24 bits of robot index,
32 bits of node index. Robots and landmarks get compact indices in order of first appearance. A
landmark key's low 24 bits are its index; bits 24-55 number its copies (a surveyed landmark's leaf
copy per measurement, estimator.shared_graph), 0 for the landmark itself.
`describe(key)` prints `x3@robot2` / `l@L7` / `l@L7#12`.
"""

from __future__ import annotations

_POSE_TAG = ord("x")
_LANDMARK_TAG = ord("l")
_NODE_BITS = 32
_ROBOT_BITS = 24
_LANDMARK_BITS = 24
_COPY_BITS = 32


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
            if idx >= 1 << _LANDMARK_BITS:
                raise OverflowError("too many landmarks for the key layout")
            self._landmarks[landmark] = idx
            self._landmark_names.append(landmark)
        return (_LANDMARK_TAG << 56) | idx

    def landmark_copy(self, landmark: str, n: int) -> int:
        """Key of copy number n (>= 1) of a landmark."""
        if not 1 <= n < 1 << _COPY_BITS:
            raise OverflowError(f"landmark copy {n} out of range")
        return self.landmark(landmark) | (n << _LANDMARK_BITS)

    @staticmethod
    def is_landmark(key: int) -> bool:
        """A landmark or one of its copies."""
        return key >> 56 == _LANDMARK_TAG

    @staticmethod
    def is_landmark_copy(key: int) -> bool:
        return key >> 56 == _LANDMARK_TAG and (key >> _LANDMARK_BITS) & ((1 << _COPY_BITS) - 1) != 0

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
            name = self._landmark_names[key & ((1 << _LANDMARK_BITS) - 1)]
            copy = (key >> _LANDMARK_BITS) & ((1 << _COPY_BITS) - 1)
            return f"l@{name}#{copy}" if copy else f"l@{name}"
        return f"?{key}"
