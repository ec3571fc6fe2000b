"""Real journeys (issue 30): TTOBench trains, exact courses, a step model with braking and
regeneration, timing points. The thesis's model (trainlib.physics, trainlib.optimal) is unchanged."""
from .trains import (FREIGHT_SERVICE_DECEL_MPS2, NO_LIMIT_KN, TrainModel, freight_train, load_train,
                     read_ttobench_train, train_to_ttobench)
from .course import Course, course_from_route
