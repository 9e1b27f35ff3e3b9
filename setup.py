from glob import glob
import os
import subprocess

from setuptools import Extension, find_packages, setup
from setuptools.command.build_ext import build_ext

PACKAGE = 'itrs_ros'

# Executables, installed to lib/itrs_ros so that `ros2 run itrs_ros <name>` finds them.
CONSOLE_SCRIPTS = [
    'simulator = itrs_ros.nodes.simulator_node:main',
    'perception = itrs_ros.nodes.perception_node:main',
    'decision = itrs_ros.nodes.decision_node:main',
    'trainer = itrs_ros.nodes.trainer_node:main',
    'episode_recorder = itrs_ros.nodes.recorder_node:main',
    'lifecycle_manager = itrs_ros.nodes.lifecycle_manager:main',
    'itrs_bringup = itrs_ros.tools.bringup:main',
    'itrs_cli = itrs_ros.tools.cli:main',
    'smoke_server = itrs_ros.tools.smoke:server_main',
    'smoke_client = itrs_ros.tools.smoke:client_main',
]


class SharedLibrary(Extension):
    """
    A plain C++ shared library (no Python API), loaded at run time with ctypes.

    It is named ``<module path>.so``, without the interpreter's extension suffix, so that
    the loader finds it under one name in the source tree and in any install.
    """


class BuildNative(build_ext):
    """
    build_ext that compiles SharedLibrary extensions with the C++ compiler directly.

    ``-march=native`` is tried first: the library is built on the machine that runs it
    (``colcon build``, ``pip install``); a compiler that rejects it gets a second try
    without. ``setup.py develop`` (``colcon build --symlink-install``) builds in place.
    """

    FLAGS = ['-O3', '-std=c++17', '-shared', '-fPIC', '-fno-math-errno']

    def get_ext_filename(self, fullname):
        ext = self.ext_map.get(fullname) if hasattr(self, 'ext_map') else None
        if isinstance(ext, SharedLibrary):
            return os.path.join(*fullname.split('.')) + '.so'
        return super().get_ext_filename(fullname)

    def build_extension(self, ext):
        if not isinstance(ext, SharedLibrary):
            return super().build_extension(ext)
        target = self.get_ext_fullpath(ext.name)
        inputs = list(ext.sources) + list(ext.depends)
        if (not self.force and os.path.exists(target)
                and os.path.getmtime(target) >= max(os.path.getmtime(f) for f in inputs)):
            return
        os.makedirs(os.path.dirname(target), exist_ok=True)
        compiler = os.environ.get('CXX', 'g++')
        tmp = f'{target}.{os.getpid()}.tmp'
        errors = []
        try:
            for arch in (['-march=native'], []):
                cmd = [compiler, *self.FLAGS, *arch, *ext.extra_compile_args, *ext.sources,
                       '-o', tmp]
                self.announce(' '.join(cmd), level=2)
                try:
                    proc = subprocess.run(cmd, capture_output=True, text=True)
                except OSError as exc:
                    errors.append(f'$ {" ".join(cmd)}\n{exc}')
                    break
                if proc.returncode == 0:
                    os.replace(tmp, target)
                    return
                errors.append(f'$ {" ".join(cmd)}\n{proc.stderr}')
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
        raise RuntimeError(f'building {ext.name} failed (set CXX to choose the C++ compiler):\n'
                           + '\n'.join(errors))

    def copy_file(self, infile, outfile, *args, **kwargs):
        # The in-place copy (develop) lands beside a library that running processes may
        # have loaded or be loading: swap it in whole rather than rewrite it.
        tmp = f'{outfile}.{os.getpid()}.tmp'
        super().copy_file(infile, tmp, *args, **kwargs)
        os.replace(tmp, outfile)
        return outfile, 1


setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(include=['itrs_ros', 'itrs_ros.*', 'sim_bridge', 'sim_bridge.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config', glob('config/*.yaml') + glob('config/*.xml')),
        ('share/' + PACKAGE + '/launch', glob('launch/*.launch.py')),
    ],
    ext_modules=[SharedLibrary(
        'itrs_ros.core.tree._native.treecore',
        sources=['itrs_ros/core/tree/_native/treecore.cpp'])],
    cmdclass={'build_ext': BuildNative},
    install_requires=['setuptools'],
    # colcon test runs pytest only for a package that names it as a test dependency.
    extras_require={'test': ['pytest']},
    zip_safe=False,
    maintainer='ITRS maintainers',
    maintainer_email='itrs@example.com',
    description='ITRS: learning truck-unloading decisions with minimal simulator runs',
    license='Apache-2.0',
    entry_points={'console_scripts': CONSOLE_SCRIPTS},
)
