"""`python -m services.evaluator`: run the evaluator service (mac up launches it this way)."""

from common.service import service_main
from services.evaluator.server import run

if __name__ == "__main__":
    service_main("evaluator", run)
