"""setuptools build of the iabc_ros ament_python package.

`pip install -e .` (scripts/setup.sh) puts the console scripts into .venv/bin;
`colcon build` installs them into lib/iabc_ros (setup.cfg) so `ros2 run iabc_ros <name>` works.
"""
import os
from glob import glob

from setuptools import find_packages, setup

package_name = 'iabc_ros'
here = os.path.dirname(os.path.abspath(__file__))


def _version():
    ns = {}
    with open(os.path.join(here, package_name, '__init__.py'), encoding='utf-8') as f:
        for line in f:
            if line.startswith('__version__'):
                exec(line, ns)  # noqa: S102 - our own one-line version constant
                return ns['__version__']
    raise RuntimeError('iabc_ros/__init__.py has no __version__')


def _share(subdir, pattern='*'):
    """data_files entry for share/iabc_ros/<subdir>, only if that folder has files."""
    files = sorted(p for p in glob(os.path.join(subdir, pattern)) if os.path.isfile(p))
    return [(os.path.join('share', package_name, subdir), files)] if files else []


def _share_tree(subdir):
    """data_files entries for share/iabc_ros/<subdir> and every folder below it (the bags:
    `ros2 run iabc_ros iabc demo` finds them there, iabc_ros.cli.demo.bundled_bags_dir)."""
    out = []
    for folder, dirs, _files in os.walk(subdir):  # top-down, in sorted order
        dirs[:] = sorted(d for d in dirs if not d.startswith(('.', '__')))
        out += _share(folder)
    return out


setup(
    name=package_name,
    version=_version(),
    packages=find_packages(exclude=['test', 'test.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        *_share('launch', '*.launch.py'),
        *_share('config', '*.yaml'),
        *_share('rosdep', '*.yaml'),
        *_share_tree('bags'),
    ],
    install_requires=['setuptools'],
    zip_safe=False,
    maintainer='iabc_ros maintainers',
    maintainer_email='maintainers@iabc-ros.invalid',
    description='IABC hand-eye and laser-line sensor error calibration for ROS 2 measuring cells',
    license='Apache-2.0',
    python_requires='>=3.10',
    tests_require=['pytest'],
    extras_require={'test': ['pytest', 'hypothesis']},
    entry_points={
        'console_scripts': [
            'iabc = iabc_ros.cli.parser:main',
            'calibration_node = iabc_ros.nodes.calibration_node:main',
            'compensation_node = iabc_ros.nodes.compensation_node:main',
        ],
    },
)
