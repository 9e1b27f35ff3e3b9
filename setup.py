from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'itrs_ros'

# Executables, installed to lib/itrs_ros so that `ros2 run itrs_ros <name>` finds them.
CONSOLE_SCRIPTS = [
    'simulator = itrs_ros.nodes.simulator_node:main',
    'perception = itrs_ros.nodes.perception_node:main',
    'decision = itrs_ros.nodes.decision_node:main',
    'trainer = itrs_ros.nodes.trainer_node:main',
    'episode_recorder = itrs_ros.nodes.recorder_node:main',
    'itrs_bringup = itrs_ros.tools.bringup:main',
    'itrs_cli = itrs_ros.tools.cli:main',
    'smoke_server = itrs_ros.tools.smoke:server_main',
    'smoke_client = itrs_ros.tools.smoke:client_main',
]

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(include=['itrs_ros', 'itrs_ros.*', 'sim_bridge', 'sim_bridge.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config', glob('config/*.yaml')),
    ],
    install_requires=['setuptools'],
    zip_safe=False,
    maintainer='ITRS maintainers',
    maintainer_email='itrs@example.com',
    description='ITRS: learning truck-unloading decisions with minimal simulator runs',
    license='Apache-2.0',
    entry_points={'console_scripts': CONSOLE_SCRIPTS},
)
