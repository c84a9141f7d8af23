"""`python -m services.actor`: run the actor service (mac up launches it this way)."""

from common.service import service_main
from services.actor.server import run

if __name__ == "__main__":
    service_main("actor", run)
