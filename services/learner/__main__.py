"""`python -m services.learner`: run the learner service (mac up launches it this way)."""

from common.service import service_main
from services.learner.server import run

if __name__ == "__main__":
    service_main("learner", run)
