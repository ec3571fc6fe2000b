"""Real journeys (issue 30): TTOBench trains, exact courses, a step model with braking and
regeneration, timing points. The thesis's model (trainlib.physics, trainlib.optimal) is unchanged.

Physics side (this file's imports): trains (TrainModel, TTOBench train files, the thesis's freight
train), course (Course: nodes, grade and limit per step), physics (the step model, Trajectory, the
minimum-running-time envelope), journey (timing points, legs). The optimum (optimum.py) adds its own
export line below; nothing here imports it, so the package imports without it.
"""
from .trains import (FREIGHT_SERVICE_DECEL_MPS2, NO_LIMIT_KN, TRAINS_DIR, TrainModel, freight_train, load_train,
                     read_ttobench_train, train_to_ttobench)
from .course import Course, course_from_route
from .physics import (LIMIT_TOL, Trajectory, envelope_speeds, minimum_running_time, net_force_n, simulate_controls,
                      simulate_controls_reference, simulate_speeds, step_exit_speed, trajectory_from_speeds)
from .journey import Journey, TimingPoint, journey_between_stops, read_ttobench_journey
from .optimum import JourneyConfig, JourneyResult, solve_journey
