"""ament_python build script for wiener_mapping (also a plain pip-installable package)."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'wiener_mapping'

setup(
    name=PACKAGE,
    version='0.1.0',
    description='Online seabed mapping and terrain-aided localization for AUVs (ROS 2 Jazzy).',
    license='Apache-2.0',
    packages=find_packages(include=['wiener_mapping', 'wiener_mapping.*',
                                    'wiener_mapping_sim', 'wiener_mapping_sim.*']),
    package_data={'wiener_mapping': ['py.typed', 'config/*.yaml']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config', glob('config/*.yaml')),
        ('share/' + PACKAGE + '/launch', glob('launch/*.py')),
    ],
    python_requires='>=3.10',
    # The ROS client library is deliberately not listed: with an apt ROS 2 Jazzy it comes from
    # the distribution; without one, requirements.txt installs the pinned PyPI wheels.
    install_requires=[
        'numpy>=1.24',
        'scipy>=1.10',
        'rosbags>=0.11.9',   # reading bags, the Jazzy typestore, CDR (public API only)
        'mcap>=1.1',         # writing .mcap files with chunk CRCs, checking their structure
        'PyYAML>=5.4',       # metadata.yaml, parameter files
    ],
    extras_require={'test': ['pytest', 'pyproj', 'xarray', 'cfchecker', 'rasterio'],
                    'reports': ['matplotlib', 'tqdm'],
                    'gis': ['rasterio'],      # map.tif (wiener_mapping.io.geotiff)
                    'cluster': ['distributed']},
    zip_safe=True,
    entry_points={
        'console_scripts': [
            'wiener-mapping = wiener_mapping.tools.cli:main',
            'estimator_node = wiener_mapping.ros.estimator_node:main',
            'sim_node = wiener_mapping_sim.sim_node:main',
            'bag_record = wiener_mapping.ros.bag_record:main',
            'bag_replay = wiener_mapping.ros.bag_replay:main',
        ],
    },
)
