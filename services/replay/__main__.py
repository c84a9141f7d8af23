"""`python -m services.replay`: run the replay service (mac up launches it this way)."""

from common.service import service_main
from services.replay.server import run

if __name__ == "__main__":
    service_main("replay", run)
