# There: source this from the repo root. It lays the checkout out as the installed package
# (kernels/ -> plgslam/kernels, bindings/ -> plgslam/bindings) under /root/src, no pip needed.
rm -rf /root/src && mkdir -p /root/src
cp -r plgslam /root/src/ && cp -r kernels /root/src/plgslam/kernels && cp -r bindings /root/src/plgslam/bindings
export PYTHONPATH=/root/src:/root/site${PYTHONPATH:+:$PYTHONPATH}
export PYTHONUNBUFFERED=1
