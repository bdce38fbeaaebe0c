# A whole synthetic-oracle experiment: `docker compose --profile cpu up` (or `--profile gpu`),
# Project name: COMPOSE_PROJECT_NAME in .env.
# scaled out with `--scale ray-worker=N` (or ray-worker-gpu). Settings come from .env (see
# .env.example); secrets only from the environment.

x-image: &image
  image: ${CBRLHF_IMAGE:-cbrlhf:latest}
  build:
    context: .
    args:
      TORCH_INDEX: ${TORCH_INDEX:-https://download.pytorch.org/whl/cpu}
  restart: unless-stopped

x-app-env: &app-env
  CBRLHF_DATABASE_URL: postgresql+psycopg://cbrlhf:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}@postgres:5432/cbrlhf
  CBRLHF_ADMIN_TOKEN: ${CBRLHF_ADMIN_TOKEN:?set CBRLHF_ADMIN_TOKEN}
  CBRLHF_TRAINER_TOKEN: ${CBRLHF_TRAINER_TOKEN:?set CBRLHF_TRAINER_TOKEN}
  CBRLHF_ORACLE_TOKEN: ${CBRLHF_ORACLE_TOKEN:?set CBRLHF_ORACLE_TOKEN}
  CBRLHF_RAY_ADDRESS: http://ray-head:8265

services:
  postgres:
    image: postgres:15
    restart: unless-stopped
    environment:
      POSTGRES_USER: cbrlhf
      POSTGRES_DB: cbrlhf
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U cbrlhf -d cbrlhf"]
      interval: 5s
      timeout: 5s
      retries: 20
    profiles: [cpu, gpu]

  api:
    <<: *image
    environment: *app-env
    command: ["sh", "-c", "cbrlhf db upgrade && exec cbrlhf serve --host 0.0.0.0 --port 8000"]
    ports:
      - "${CBRLHF_API_PORT:-8000}:8000"
    volumes:
      - clips:/data
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://localhost:8000/healthz"]
      interval: 5s
      timeout: 5s
      retries: 30
    profiles: [cpu, gpu]

  ray-head:
    <<: *image
    command: ["ray", "start", "--head", "--block", "--port=6379", "--dashboard-host=0.0.0.0",
              "--num-cpus=${RAY_HEAD_CPUS:-2}", "--disable-usage-stats"]
    environment:
      RAY_AUTH_MODE: disabled
      # Ray's workers at full priority, the trainer among them (Ray's default is niceness
      # 15); the clip workers lower their own (docs/pipeline.md)
      RAY_worker_niceness: "0"
    shm_size: 2gb
    ports:
      - "${RAY_DASHBOARD_PORT:-8265}:8265"
    volumes:
      - runs:/runs
    healthcheck:
      test: ["CMD", "ray", "status", "--address=localhost:6379"]
      interval: 5s
      timeout: 10s
      retries: 30
    profiles: [cpu, gpu]

  ray-worker:
    <<: *image
    command: ["ray", "start", "--address=ray-head:6379", "--block",
              "--num-cpus=${RAY_WORKER_CPUS:-2}", "--disable-usage-stats"]
    environment:
      RAY_AUTH_MODE: disabled
      RAY_worker_niceness: "0"
      MUJOCO_GL: osmesa
    shm_size: 2gb
    volumes:
      - runs:/runs
    depends_on:
      ray-head:
        condition: service_healthy
    profiles: [cpu]

  ray-worker-gpu:
    <<: *image
    build:
      context: .
      args:
        TORCH_INDEX: ${TORCH_INDEX_GPU:-https://download.pytorch.org/whl/cu124}
    command: ["ray", "start", "--address=ray-head:6379", "--block",
              "--num-cpus=${RAY_WORKER_CPUS:-2}", "--num-gpus=1", "--disable-usage-stats"]
    environment:
      RAY_AUTH_MODE: disabled
      RAY_worker_niceness: "0"
      MUJOCO_GL: egl
    shm_size: 2gb
    volumes:
      - runs:/runs
    depends_on:
      ray-head:
        condition: service_healthy
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    profiles: [gpu]

  trainer:
    <<: *image
    # A crash starts it again, and `cbrlhf run --resume` into the same run directory goes on
    # from its last checkpoint (the first start has none: a new run); a finished run (exit 0)
    # stays finished.
    restart: on-failure:5
    environment:
      RAY_AUTH_MODE: disabled
      CBRLHF_TOKEN: ${CBRLHF_TRAINER_TOKEN:?set CBRLHF_TRAINER_TOKEN}
    shm_size: 2gb
    # A Ray driver needs a raylet on its own machine: the container joins the cluster as a
    # node without CPUs (the trainer actor and the workers run on the others), then drives.
    # On a busy machine joining can time out ("the GCS has become overloaded"): it is tried
    # again after growing waits, and after the last the container fails for its restart policy.
    command: ["sh", "-c", "for retry_in_s in 5 10 20 40 0; do
              ray start --address=ray-head:6379 --num-cpus=0 --disable-usage-stats && break;
              [ $$retry_in_s = 0 ] && echo 'ray start failed: giving up' >&2 && exit 1;
              echo \"ray start failed: trying again in $$retry_in_s s\" >&2;
              ray stop --force; sleep $$retry_in_s; done;
              exec cbrlhf run --ray-address auto --api http://api:8000
              --env ${CBRLHF_ENV:-Swimmer} --algo ${CBRLHF_ALGO:-cb-rlhf}
              --preset ${CBRLHF_PRESET:-demo} --seed ${CBRLHF_SEED:-0}
              --workers ${CBRLHF_WORKERS:-2} --no-clips --out /runs/compose
              $$([ -f /runs/compose/checkpoint.pt ] && echo --resume)"]
    volumes:
      - runs:/runs
    depends_on:
      api:
        condition: service_healthy
      ray-head:
        condition: service_healthy
    profiles: [cpu, gpu]

  oracle:
    <<: *image
    environment:
      CBRLHF_TOKEN: ${CBRLHF_ORACLE_TOKEN:?set CBRLHF_ORACLE_TOKEN}
    command: ["cbrlhf", "oracle", "--api", "http://api:8000", "--teacher", "${CBRLHF_TEACHER:-rational}"]
    depends_on:
      api:
        condition: service_healthy
    profiles: [cpu, gpu]

volumes:
  pgdata:
  clips:
  runs:
