# The PTN services' image: the release `ptn` binary and the libraries it loads (CPU libtorch,
# the CUDA runtime stubs libtorch_cpu links, libmujoco), the task models and a font; no build
# tools, no headers. Built by deploy/image.sh from a staged folder, not from the sources.
#
#   BASE: debian:bookworm-slim where a registry is reachable, else the local equivalent that
#   deploy/base-image.sh makes (ptn-base:bookworm).
ARG BASE=debian:bookworm-slim
FROM ${BASE}
ARG BASE
LABEL ptn.base=${BASE}

# Named volumes mounted on these folders start out owned by the service user.
RUN useradd --system --uid 10001 --user-group --home-dir /var/lib/ptn --create-home \
        --shell /usr/sbin/nologin ptn \
    && install -d -o ptn -g ptn /var/lib/ptn/runs /tmp/iceoryx2

COPY opt/ptn /opt/ptn

ENV LD_LIBRARY_PATH=/opt/ptn/lib \
    PTN_ASSETS_DIR=/opt/ptn/share/assets \
    PTN_FONT=/opt/ptn/share/fonts/DejaVuSans.ttf \
    RUST_LOG=info

USER ptn
WORKDIR /var/lib/ptn
ENTRYPOINT ["/opt/ptn/bin/ptn"]
CMD ["--help"]
