"""The vehicle both autopilot peers fly: a point mass that goes to the position target at up
to 1.5 m/s (slowing within 0.75 m of it), turns at up to 120 deg/s, and lands at 1 m/s."""

import math


class PointMass:
    def __init__(self):
        self.pos = [0.0, 0.0, 0.0]  # north, east, down
        self.vel = [0.0, 0.0, 0.0]
        self.yaw = 0.0

    def fly_to(self, target, dt):
        """One step towards target = (north, east, down, yaw)."""
        step = [target[i] - self.pos[i] for i in range(3)]
        d = math.sqrt(sum(s * s for s in step))
        v = min(1.5, 2.0 * d)
        self.vel = [v * s / d if d > 1e-9 else 0.0 for s in step]
        for i in range(3):
            self.pos[i] += self.vel[i] * dt
        dy = (target[3] - self.yaw + math.pi) % (2 * math.pi) - math.pi
        turn = math.radians(120) * dt
        self.yaw += max(-turn, min(turn, dy))

    def descend(self, dt):
        """One step of a landing; True once on the ground."""
        self.pos[2] = min(0.0, self.pos[2] + 1.0 * dt)
        self.vel = [0.0, 0.0, 1.0]
        if self.pos[2] >= 0.0:
            self.vel = [0.0, 0.0, 0.0]
            return True
        return False

    def hold(self):
        self.vel = [0.0, 0.0, 0.0]
