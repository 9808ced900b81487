"""The simulated 1:10 race car: a dynamic single-track model with Pacejka tyres, actuators and delay.

The plant is written in Frenet coordinates along the racing line, so the closed loop needs no map
projection: state ``(s, n, mu, vx, vy, r, delta)`` = arc length along the racing line (m), lateral
offset from it (m, positive left), heading relative to it (rad), body-frame longitudinal and lateral
velocity (m/s), yaw rate (rad/s) and front steering angle (rad). Below walking speed the tyre model is
singular, so the derivatives blend into a kinematic single-track model (as TUM's and f1tenth's
simulators do); reversing is kinematic unless faster than the blend band.

The controller's commands are a speed and a steering-angle setpoint. A speed loop turns the speed
setpoint into an acceleration (limited by the motor and the brakes), a servo turns the steering
setpoint into a steering rate (limited); both act only after :attr:`Car.actuation_delay`.

Its kinematic MPC (``racellm_env.mpc``) knows none of the tyre, actuator or delay dynamics beyond a
delay-compensated start state: that is the realistic model mismatch.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import casadi as ca

STATE = ("s", "n", "mu", "vx", "vy", "r", "delta")
"""Names of the plant state entries, in order."""


@dataclass(frozen=True)
class Tyre:
    """Simplified Pacejka magic formula ``F_y = D F_z sin(C atan(B alpha))``."""

    stiffness: float
    """B, 1/rad."""
    shape: float
    """C, dimensionless."""
    peak: float
    """D, friction coefficient at the peak of the curve, dimensionless."""

    def force(self, slip_angle, normal_load):
        """Lateral force in N for a slip angle in rad and a normal load in N."""
        return self.peak * normal_load * ca.sin(self.shape * ca.atan(self.stiffness * slip_angle))


@dataclass(frozen=True)
class Car:
    """Physical constants of the simulated car (values of a typical F1TENTH-class 1:10 car)."""

    mass: float = 3.54
    """Mass, kg."""
    yaw_inertia: float = 0.058
    """Moment of inertia about the vertical axis, kg m^2."""
    lf: float = 0.162
    """Distance from the centre of gravity to the front axle, m."""
    lr: float = 0.145
    """Distance from the centre of gravity to the rear axle, m."""
    width: float = 0.30
    """Overall width, m (for drawing)."""
    front_tyre: Tyre = Tyre(stiffness=5.0, shape=1.6, peak=1.0)
    """Front tyre curve (peak lateral grip about 9.8 m/s^2 at 0.3 rad slip)."""
    rear_tyre: Tyre = Tyre(stiffness=6.0, shape=1.6, peak=1.0)
    """Rear tyre curve: slightly stiffer than the front, so the car understeers at the limit."""
    max_steer: float = 0.4
    """Largest steering angle, rad."""
    max_steer_rate: float = 3.2
    """Largest steering rate of the servo, rad/s."""
    steer_time_constant: float = 0.05
    """Time constant of the steering servo's response to its setpoint, s."""
    speed_time_constant: float = 0.05
    """Time constant of the speed loop: it requests (setpoint - speed) / this acceleration, s."""
    max_drive_accel: float = 7.0
    """Largest acceleration the motor gives while speeding up (either direction), m/s^2."""
    max_brake_decel: float = 9.0
    """Largest deceleration the brakes give while slowing down, m/s^2."""
    actuation_delay: float = 0.125
    """Time from a command to its effect on the actuators, s."""
    kinematic_below: float = 0.5
    """Speed below which the model is purely kinematic, m/s."""
    dynamic_above: float = 1.0
    """Speed above which the model is purely dynamic, m/s."""
    kinematic_time_constant: float = 0.02
    """Time constant pulling lateral velocity and yaw rate to their kinematic values at low speed, s."""
    gravity: float = 9.81
    """Gravitational acceleration, m/s^2."""

    def under(self, grip, mass) -> Car:
        """This car on tyres ``grip`` times as grippy and ``mass`` times as heavy (numbers or CasADi symbols).

        Grip scales both tyres' peak friction; the accelerations of the motor and the brakes are capped
        at the longitudinal friction limit ``grip * gravity``. Mass scales the mass and the yaw inertia
        (a load at the centre of gravity); the motor and brake forces stay, so their accelerations
        scale as ``1 / mass``. The tyres' lateral forces grow with the normal load, so grip, not mass,
        sets the cornering limit. ``under(1, 1)`` drives exactly like this car.
        """
        return replace(
            self,
            mass=self.mass * mass,
            yaw_inertia=self.yaw_inertia * mass,
            front_tyre=replace(self.front_tyre, peak=self.front_tyre.peak * grip),
            rear_tyre=replace(self.rear_tyre, peak=self.rear_tyre.peak * grip),
            max_drive_accel=ca.fmin(self.max_drive_accel / mass, grip * self.gravity),
            max_brake_decel=ca.fmin(self.max_brake_decel / mass, grip * self.gravity),
        )

    @property
    def wheelbase(self) -> float:
        """Distance between the axles, m."""
        return self.lf + self.lr

    def derivatives(self, state, command, curvature):
        """State derivative, and body-frame longitudinal and lateral acceleration (CasADi expressions).

        ``command`` is the active ``(speed, steering)`` setpoint; ``curvature`` is the racing line's
        curvature at ``state[0]`` in 1/m.
        """
        _s, n, mu, vx, vy, r, delta = (state[i] for i in range(7))
        speed_setpoint, steer_setpoint = command[0], command[1]
        # Actuators: speed loop (motor while speeding up, brakes while slowing down) and steering servo.
        request = (speed_setpoint - vx) / self.speed_time_constant
        limit = ca.if_else(request * vx >= 0, self.max_drive_accel, self.max_brake_decel)
        accel = ca.fmin(ca.fmax(request, -limit), limit)
        steer_target = ca.fmin(ca.fmax(steer_setpoint, -self.max_steer), self.max_steer)
        steer_rate = ca.fmin(
            ca.fmax((steer_target - delta) / self.steer_time_constant, -self.max_steer_rate),
            self.max_steer_rate,
        )
        # Tyres: slip angles in each wheel's frame, valid forwards and backwards.
        front_lateral_speed = vy + self.lf * r
        front_long = vx * ca.cos(delta) + front_lateral_speed * ca.sin(delta)
        front_lat = -vx * ca.sin(delta) + front_lateral_speed * ca.cos(delta)
        slip_front = -ca.atan2(front_lat, ca.fmax(ca.fabs(front_long), 0.1))
        slip_rear = -ca.atan2(vy - self.lr * r, ca.fmax(ca.fabs(vx), 0.1))
        load = self.mass * self.gravity / self.wheelbase
        force_front = self.front_tyre.force(slip_front, load * self.lr)
        force_rear = self.rear_tyre.force(slip_rear, load * self.lf)
        ax_dynamic = accel - force_front * ca.sin(delta) / self.mass
        ay_dynamic = (force_rear + force_front * ca.cos(delta)) / self.mass
        yaw_accel_dynamic = (self.lf * force_front * ca.cos(delta) - self.lr * force_rear) / self.yaw_inertia
        # Kinematic single-track values for low speed.
        yaw_rate_kinematic = vx * ca.tan(delta) / self.wheelbase
        tau = self.kinematic_time_constant
        blend = ca.fmin(
            ca.fmax((ca.fabs(vx) - self.kinematic_below) / (self.dynamic_above - self.kinematic_below), 0), 1
        )
        ax = blend * ax_dynamic + (1 - blend) * accel
        ay = blend * ay_dynamic + (1 - blend) * vx * r
        vx_dot = ax + vy * r * blend
        vy_dot = blend * (ay_dynamic - vx * r) + (1 - blend) * (self.lr * yaw_rate_kinematic - vy) / tau
        r_dot = blend * yaw_accel_dynamic + (1 - blend) * (yaw_rate_kinematic - r) / tau
        # Frenet kinematics along the racing line.
        s_dot = (vx * ca.cos(mu) - vy * ca.sin(mu)) / (1 - n * curvature)
        n_dot = vx * ca.sin(mu) + vy * ca.cos(mu)
        mu_dot = r - curvature * s_dot
        return ca.vertcat(s_dot, n_dot, mu_dot, vx_dot, vy_dot, r_dot, steer_rate), ax, ay
