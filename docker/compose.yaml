# docker compose -f docker/compose.yaml up --build
# Put the artifact folder written by `vxp export` in ./artifacts (or set VXP_ARTIFACTS_DIR) and set the admin
# token in the environment or an .env file next to this file (VXP_ADMIN_TOKEN=<a long random string>); without
# it the service is read-only.
services:
  vxp:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: vxp-service
    ports:
      - "127.0.0.1:8000:8000"
    environment:
      VXP_ADMIN_TOKEN: ${VXP_ADMIN_TOKEN:-}  # empty: read-only, writes are refused with a message
      VXP_READ_TOKEN: ${VXP_READ_TOKEN:-}
      VXP_THREADS: ${VXP_THREADS:-}  # empty: one per core the container sees; set it to a CPU limit (--cpus)
    volumes:
      - ${VXP_ARTIFACTS_DIR:-./artifacts}:/artifacts:ro
      - vxp-store:/store
    restart: unless-stopped

volumes:
  vxp-store:
