"""A FactorContext over fixed keys for the factor tests: observer "a" is key 1, target robot "b"
key 2, any landmark key 3; no robust kernel (the factor's own noise model is what is tested)."""


class Ctx:
    def pose_key(self, robot, stamp_ns):
        return {"a": 1, "b": 2}[robot]

    def landmark_key(self, landmark):
        return 3

    def observed_landmark_key(self, landmark, stamp_ns):
        return 3

    def robust(self, noise):
        return noise
