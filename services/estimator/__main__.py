from common.node import service_main
from services.estimator.node import build
from services.estimator.settings import EstimatorSettings

if __name__ == "__main__":
    service_main("estimator", EstimatorSettings, build)
