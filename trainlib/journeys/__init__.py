"""Real journeys (issue 30): TTOBench trains, exact courses, a step model with braking and
regeneration, timing points. The thesis's model (trainlib.physics, trainlib.optimal) is unchanged."""
from .trains import (FREIGHT_SERVICE_DECEL_MPS2, NO_LIMIT_KN, TrainModel, freight_train, load_train,
                     read_ttobench_train, train_to_ttobench)
from .course import Course, course_from_route
from .physics import (Trajectory, minimum_running_time, net_force_n, simulate_controls, simulate_controls_reference,
                      step_exit_speed, trajectory_from_speeds)
