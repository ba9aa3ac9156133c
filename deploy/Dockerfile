# The tap image: the `tap` binary, the libtorch libraries it links, the configs, the zenoh
# configs and the tactile tasks' data, on Debian bookworm (which provides glibc and libstdc++).
#
# The build context is the folder deploy/build-image.sh stages (deploy/image/): it builds the
# binary with cargo on the host, copies what `ldd` says it needs, and runs
#   docker build -f deploy/Dockerfile -t tap:latest deploy/image
# Where `debian:bookworm-slim` cannot be pulled, deploy/base-image.sh makes it from Debian's
# packages first (build-image.sh calls it).
ARG BASE_IMAGE=debian:bookworm-slim
FROM ${BASE_IMAGE}

COPY rootfs/usr/local/bin/tap /usr/local/bin/tap
COPY rootfs/opt/tap /opt/tap
# The run folder (a named volume in docker-compose.yml) belongs to the unprivileged user.
COPY --chown=10001:10001 rootfs/var/lib/tap /var/lib/tap

# TAP_CONFIG: what `tap actor`, `replay`, `learner`, `evaluator` and `stats` train or show
# unless told otherwise (docker-compose.yml passes its own).
ENV LD_LIBRARY_PATH=/opt/tap/lib \
    TAP_DATA_DIR=/opt/tap/data \
    TAP_CONFIG=/opt/tap/configs/circle_square_crossq.toml \
    OMP_NUM_THREADS=1 \
    MKL_NUM_THREADS=1
USER 10001:10001
WORKDIR /var/lib/tap
VOLUME /var/lib/tap
# zenoh's default port: the router listens here.
EXPOSE 7447
ENTRYPOINT ["/usr/local/bin/tap"]
CMD ["--help"]
